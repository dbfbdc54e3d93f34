"""metrics.csv and the TensorBoard sink, read back with TensorBoard's own event reader."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
from typer.testing import CliRunner

from e2eqp_cli.cli import app

ROOT = Path(__file__).resolve().parents[2]
SPEC = str(ROOT / "tests" / "assets" / "di_mpc.yaml")
runner = CliRunner()


def _train(tmp_path, *extra):
    out = str(tmp_path / "runs")
    res = runner.invoke(app, ["train", SPEC, "--out", out, "-q", "--set", "train.iterations=4",
                              "--set", "train.rollouts=8", *extra])
    assert res.exit_code == 0, res.output
    run = next((tmp_path / "runs" / "di_mpc").iterdir())
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    return run, [r for r in rows if "iteration" in r]


def test_tensorboard_scalars_parameters_and_figure_read_back(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run, rows = _train(tmp_path, "--set", "log.tensorboard=true")
    acc = EventAccumulator(str(run / "tensorboard"), size_guidance={"scalars": 0, "images": 0})
    acc.Reload()
    loss = acc.Scalars("train/loss")
    assert [e.step for e in loss] == [r["iteration"] for r in rows]
    assert [e.value for e in loss] == pytest.approx([r["loss"] for r in rows], rel=1e-6)  # stored as float32
    # θ after step k is the θ at which row k+1 was evaluated; the weights, not their logarithms
    q0 = acc.Scalars("theta/policy.Q.diag[0]")
    for e in q0[:-1]:
        nxt = next(r for r in rows if r["iteration"] == e.step + 1)
        assert e.value == pytest.approx(math.exp(nxt["params"]["policy.Qw.log_diag"][0]), rel=1e-6)
    assert "figures/training_curve" in acc.Tags()["images"]
    assert "spec/text_summary" in acc.Tags()["tensors"]  # the resolved spec as text


def test_metrics_csv_always_written_and_no_tensorboard_by_default(tmp_path):
    run, rows = _train(tmp_path)
    assert not (run / "tensorboard").exists()
    with open(run / "metrics.csv", newline="") as fh:
        recs = list(csv.DictReader(fh))
    assert [int(r["iteration"]) for r in recs] == [r["iteration"] for r in rows]
    assert [float(r["loss"]) for r in recs] == pytest.approx([r["loss"] for r in rows], rel=1e-15)
    assert "theta.policy.R.diag" in recs[0]
