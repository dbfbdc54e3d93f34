"""`e2eqp compare` and the per-vehicle CSV beside eval.json."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from e2eqp_cli.cli import app
from e2eqp_cli.compare import compare, read_per_vehicle
from e2eqp_cli.runs import RunDir

ROOT = Path(__file__).resolve().parents[2]
SPEC = str(ROOT / "tests" / "assets" / "di_projection.yaml")
runner = CliRunner()


@pytest.fixture(scope="module")
def evals(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cmp")
    out = str(tmp / "runs")
    res = runner.invoke(app, ["train", SPEC, "--out", out, "-q", "--set", "train.iterations=3"])
    assert res.exit_code == 0, res.output
    run = next((tmp / "runs" / "di_projection").iterdir())
    res = runner.invoke(app, ["eval", str(run), "--fleet", "40"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["eval", SPEC, "--out", out, "--fleet", "40", "--untrained"])
    assert res.exit_code == 0, res.output
    return tmp, run, RunDir(tmp / "runs" / "di_projection").eval_json  # the newest evaluation there


def test_per_vehicle_csv_is_the_fleet_in_order(evals):
    from e2eqp_cli.assemble import build_experiment
    from e2eqp_cli.config import load_spec
    from e2eqp_cli.sampling import sample_batch

    _, run, _ = evals
    ev_path = RunDir(run).eval_json
    ev = json.loads(ev_path.read_text())
    v = read_per_vehicle(ev_path.with_suffix(".csv"))
    assert ev["per_vehicle"] == str(ev_path.with_suffix(".csv"))
    assert len(v["J"]) == 40 and list(v["vehicle"]) == list(range(40))
    # the summary's statistics are those of the CSV's column
    assert ev["metrics"]["J"]["p95"] == pytest.approx(np.percentile(v["J"], 95), rel=1e-12)
    assert ev["metrics"]["J"]["max"] == pytest.approx(v["J"].max(), rel=1e-12)
    # the initial states are the seeded fleet's, vehicle by vehicle
    ls = load_spec(run / "resolved.yaml")
    exp = build_experiment(ls)
    b = sample_batch(ls.spec, exp.plant, n_plants=40, n_rollouts=1, T=ls.spec.objective.horizon,
                     gen=torch.Generator().manual_seed(ls.spec.eval.seed), init=ls.spec.eval.initial_state,
                     plant_sampling="random", dtype=torch.float64, disturbance=ls.spec.eval.disturbance,
                     randomize=ls.spec.plant.randomize)
    np.testing.assert_array_equal(v["x0.position"], b.x0[:, 0].numpy())
    assert ev["units"]["J"] == "loss units"


def test_compare_table_and_cdf(evals, tmp_path):
    _, run, untrained = evals
    cmp = compare([run, untrained])
    assert cmp["labels"] == ["di_projection", "di_projection (untrained)"]
    assert cmp["metric"] == "J"
    vt = read_per_vehicle(RunDir(run).eval_json.with_suffix(".csv"))["J"]
    st = cmp["table"]["J"]["di_projection"]
    assert st["median"] == pytest.approx(np.median(vt)) and st["std"] == pytest.approx(vt.std())
    assert st["worst_vehicle"] == int(np.argmax(vt))
    assert cmp["warnings"] == []
    fig = tmp_path / "c.png"
    res = runner.invoke(app, ["compare", str(run), str(untrained), "--label", "trained", "--label", "initial",
                              "--figure", str(fig)], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    assert "trained" in res.output and "initial" in res.output and "p99" in res.output
    assert fig.stat().st_size > 5000
    js = json.loads(fig.with_suffix(".json").read_text())
    assert js["table"]["J"]["trained"]["max"] == pytest.approx(vt.max())


def test_compare_errors(evals, tmp_path):
    _, run, untrained = evals
    res = runner.invoke(app, ["compare", str(run), "--metric", "landing_eror"])
    assert res.exit_code == 2 and "no evaluation has `landing_eror`" in res.output
    res = runner.invoke(app, ["compare", str(run), str(untrained), "--label", "one"])
    assert res.exit_code == 2 and "--label given 1 times for 2" in res.output
    res = runner.invoke(app, ["compare", str(tmp_path)])
    assert res.exit_code == 2 and "no evaluation in this run directory" in res.output
    bad = tmp_path / "x.json"
    bad.write_text("{}")
    res = runner.invoke(app, ["compare", str(bad)])
    assert res.exit_code == 2 and "not an eval JSON" in res.output


def test_compare_warns_on_different_fleets(evals, tmp_path):
    tmp, run, untrained = evals
    res = runner.invoke(app, ["eval", SPEC, "--out", str(tmp_path), "--fleet", "30", "--untrained"])
    assert res.exit_code == 0, res.output
    cmp = compare([run, RunDir(tmp_path / "di_projection").eval_json])
    assert any("different fleets" in w for w in cmp["warnings"])


def test_tables_to_a_pipe_keep_every_digit():
    import io

    from rich.console import Console
    from rich.table import Table

    from e2eqp_cli.compare import print_table

    t = Table()
    for c in ("controller", "K", "‖T‖₂", "‖T‖∞", "ρ"):
        t.add_column(c)
    row = ("K_θ (learned controller)", "[0.924677685474, 1.640356081076]", "0.434772908560", "1.585411035635", "0.916835743369")
    t.add_row(*row)
    buf = io.StringIO()
    con = Console(file=buf, width=80)  # a file: not a terminal, 80 columns
    print_table(con, t)
    text = buf.getvalue()
    assert all(v in text for v in row), text
    assert con.width == 80
