"""Real commands on tiny specs: train, eval, report, show, sweep; exit codes."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from e2eqp_cli.cli import app
from e2eqp_cli.logs.mcap import read_mcap

ROOT = Path(__file__).resolve().parents[2]
SPEC = str(ROOT / "tests" / "assets" / "di_projection.yaml")
runner = CliRunner()


def test_train_eval_report(tmp_path):
    out = str(tmp_path / "runs")
    res = runner.invoke(app, ["train", SPEC, "--out", out, "-q", "--set", "train.iterations=4"])
    assert res.exit_code == 0, res.output
    run = next((tmp_path / "runs" / "di_projection").iterdir())
    for f in ("spec.yaml", "resolved.yaml", "metrics.jsonl", "checkpoint.pt", "rollouts.mcap"):
        assert (run / f).exists(), f
    assert "# --set train.iterations=4" in (run / "spec.yaml").read_text()
    assert "iterations: 4" in (run / "resolved.yaml").read_text()
    back = read_mcap(run / "rollouts.mcap")
    assert "version.torch" in back["metadata"]["e2eqp"]
    res = runner.invoke(app, ["eval", str(run), "--fleet", "50"])
    assert res.exit_code == 0, res.output
    ev = json.loads((run / "eval-trained-fleet50-seed12345.json").read_text())
    assert ev["fleet"] == 50 and ev["trained"] is True
    for k in ("mean", "median", "p95", "p99", "max"):
        assert k in ev["metrics"]["J"]
    # "a spec evaluates its newest run" is tested in test_eval.py on two runs with different numbers
    res = runner.invoke(app, ["report", str(run)])
    assert res.exit_code == 0, res.output
    assert (run / "figures" / "training_curve.png").stat().st_size > 1000
    assert (run / "figures" / "trajectories.png").stat().st_size > 1000


def test_untrained_eval_of_a_spec(tmp_path):
    res = runner.invoke(app, ["eval", SPEC, "--out", str(tmp_path), "--fleet", "20", "--untrained"])
    assert res.exit_code == 0, res.output
    ev = json.loads((tmp_path / "di_projection" / "eval-untrained-fleet20-seed12345.json").read_text())
    assert ev["trained"] is False and ev["fleet"] == 20


def test_show_prints_the_qp():
    res = runner.invoke(app, ["show", SPEC])
    assert res.exit_code == 0, res.output
    assert "resolved spec" in res.output and "hidden: 8" in res.output
    assert "projection" in res.output


def test_bad_target_exit_code(tmp_path):
    res = runner.invoke(app, ["eval", str(tmp_path / "nothing")])
    assert res.exit_code == 2
    assert "no such run directory or spec file" in res.output
    res = runner.invoke(app, ["eval", str(tmp_path)])
    assert res.exit_code == 2 and "not a run directory" in res.output


def test_sweep_runs_each_point(tmp_path):
    res = runner.invoke(app, ["sweep", SPEC, "--out", str(tmp_path), "--workers", "1",
                              "--set", "train.iterations=2", "--set", "sweep.path=train.lr",
                              "--set", "sweep.values=[0.01, 0.05]"])
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "di_projection" / "sweep.json").read_text())
    assert [s["point"] for s in summary] == ["train.lr=0.01", "train.lr=0.05"]
    lrs = sorted(float(line.split("lr: ")[1]) for s in summary
                 for line in (Path(s["run"]) / "resolved.yaml").read_text().splitlines() if line.strip().startswith("lr: "))
    assert lrs == [0.01, 0.05]
    res = runner.invoke(app, ["sweep", SPEC, "--out", str(tmp_path)])
    assert res.exit_code == 2 and "no `sweep:` section" in res.output


def test_diverged_run_exits_1(tmp_path, monkeypatch):
    from e2eqp_cli import rollout as ro

    monkeypatch.setattr(ro.Loss, "__call__", lambda self, traj: traj.x[-1, :, 0] * float("nan"))
    res = runner.invoke(app, ["train", SPEC, "--out", str(tmp_path), "-q", "--set", "train.iterations=12"])
    assert res.exit_code == 1
    assert "run failed" in res.output and "training diverged" in res.output
    assert "Traceback" not in res.output


def test_sweep_as_ray_tasks_in_local_mode(tmp_path):
    """The Ray path (the `ray` extra; installed by CI's dev setup) in local mode."""
    import importlib.util

    assert importlib.util.find_spec("ray") is not None, "ray is part of the dev install (make install)"
    res = runner.invoke(app, ["sweep", SPEC, "--out", str(tmp_path), "--address", "local", "--workers", "2",
                              "--set", "train.iterations=2", "--set", "sweep.path=seed", "--set", "sweep.values=[3, 4]"])
    assert res.exit_code == 0, res.output
    summary = json.loads((tmp_path / "di_projection" / "sweep.json").read_text())
    assert [s["point"] for s in summary] == ["seed=3", "seed=4"]
    assert all(Path(s["run"], "checkpoint.pt").exists() for s in summary)


def test_bad_option_values_exit_2():
    res = runner.invoke(app, ["eval", SPEC, "--fleet", "0"])
    assert res.exit_code == 2 and "fleet" in res.output
    res = runner.invoke(app, ["sweep", SPEC, "--workers", "0"])
    assert res.exit_code == 2 and "workers" in res.output
