"""Multi-parameter sweeps: grid (every combination) and random (seeded) points, summary table
and figure."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from e2eqp_cli.cli import app
from e2eqp_cli.config import load_spec
from e2eqp_cli.errors import SpecError
from e2eqp_cli.sweep import sweep_params, sweep_points

ROOT = Path(__file__).resolve().parents[2]
SPEC = str(ROOT / "tests" / "assets" / "di_projection.yaml")
runner = CliRunner()


def test_grid_points_are_every_combination():
    ls = load_spec(SPEC, ["sweep={grid: {train.lr: [0.01, 0.02], policy.hidden: [4, 8, 16]}}"])
    pts = sweep_points(ls)
    assert len(pts) == 6
    assert pts[0][0] == "train.lr=0.01, policy.hidden=4" and pts[-1][0] == "train.lr=0.02, policy.hidden=16"
    for label, ov in pts:  # every point is a valid spec with those values
        s = load_spec(SPEC, ov).spec
        assert f"train.lr={s.train.lr:g}" in label and f"policy.hidden={s.policy.hidden}" in label and s.sweep is None


def test_random_points_are_seeded_draws():
    ls = load_spec(SPEC, ["sweep={random: {train.lr: {loguniform: [0.001, 0.1]}}, n: 5, seed: 3}"])
    p = sweep_params(ls.spec.sweep)
    g = torch.Generator().manual_seed(3)
    import math

    lo, hi = math.log(0.001), math.log(0.1)
    ref = torch.exp(lo + (hi - lo) * torch.rand(5, generator=g, dtype=torch.float64)).tolist()
    assert [q["train.lr"] for q in p] == pytest.approx(ref)
    assert p == sweep_params(load_spec(SPEC, ["sweep={random: {train.lr: {loguniform: [0.001, 0.1]}}, n: 5, seed: 3}"]).spec.sweep)


def test_sweep_forms_are_exclusive():
    with pytest.raises(SpecError, match="exactly one of path \\+ values, grid, random"):
        load_spec(SPEC, ["sweep={path: train.lr, values: [0.1], grid: {train.lr: [0.1]}}"])
    with pytest.raises(SpecError, match="path and values go together"):
        load_spec(SPEC, ["sweep={path: train.lr}"])


def test_grid_sweep_runs_and_summarizes(tmp_path):
    res = runner.invoke(app, ["sweep", SPEC, "--out", str(tmp_path), "--workers", "1", "--set", "train.iterations=2",
                              "--set", "sweep={grid: {train.lr: [0.01, 0.05], policy.hidden: [4, 8]}}"])
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "di_projection" / "sweep.json").read_text())
    assert [s["params"] for s in summary] == [{"train.lr": a, "policy.hidden": b} for a in (0.01, 0.05) for b in (4, 8)]
    for s in summary:
        r = load_spec(Path(s["run"]) / "resolved.yaml").spec
        assert (r.train.lr, r.policy.hidden) == (s["params"]["train.lr"], s["params"]["policy.hidden"])
    best = min(summary, key=lambda s: s["final_loss"])
    assert f"{best['point']}" in res.output and "← best" in res.output
    assert (tmp_path / "di_projection" / "sweep.png").stat().st_size > 5000


def test_unknown_grid_path_is_named():
    with pytest.raises(SpecError, match=r"sweep\.grid\.train\.lrr.*no field `lrr`"):
        load_spec(SPEC, ["sweep={grid: {train.lrr: [0.1]}}"])
