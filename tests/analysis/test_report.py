"""`e2eqp report`: every figure written, the risk operator named, plant units declared."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from e2eqp_cli.cli import app
from e2eqp_cli.config import load_spec
from e2eqp_cli.plants import PLANTS, make_plant
from e2eqp_cli.report import _readable_history, risk_label

ROOT = Path(__file__).resolve().parents[2]
runner = CliRunner()


# lti, gymnasium and mujoco take their coordinates from the user's matrices / environment / model
@pytest.mark.parametrize("kind", sorted(k for k in PLANTS if k not in ("lti", "gymnasium", "mujoco")))
def test_every_named_plant_declares_units(kind):
    plant = make_plant(kind)
    for name in (*plant.state_names, *plant.input_names, *plant.disturbance_names):
        assert plant.unit(name), f"{kind}: no unit for `{name}`"
    assert make_plant("double_integrator").unit("velocity") == "m/s"
    assert make_plant("lander").unit("gimbal") == "rad"


def test_risk_label_is_one_line_for_the_mean_and_names_the_operators():
    lab, is_mean = risk_label(load_spec(ROOT / "tests" / "assets" / "di_mpc.yaml").spec)
    assert is_mean and "mean J" in lab
    lab, is_mean = risk_label(load_spec(ROOT / "specs" / "di_robust_hinf.yaml").spec)
    assert not is_mean and "ρ_w = max" in lab and "ρ_p = max" in lab
    lab, _ = risk_label(load_spec(ROOT / "specs" / "di_entropic.yaml").spec)
    assert "entropic(β=" in lab


def test_parameter_history_is_the_weights_not_logs():
    import math

    rows = [{"params": {"policy.Qw.log_diag": [0.0, math.log(2.0)], "policy.log_lambda_g": math.log(5.0)}}]
    h = _readable_history(rows)
    assert h["Q diag"][0].tolist() == pytest.approx([1.0, 2.0])
    assert h["lambda_g"][0].tolist() == pytest.approx([5.0])


def test_report_writes_every_figure(tmp_path):
    spec = str(ROOT / "tests" / "assets" / "di_mpc.yaml")
    out = str(tmp_path / "runs")
    res = runner.invoke(app, ["train", spec, "--out", out, "-q", "--set", "train.iterations=2", "--set", "train.rollouts=8"])
    assert res.exit_code == 0, res.output
    run = next((tmp_path / "runs" / "di_mpc").iterdir())
    res = runner.invoke(app, ["eval", str(run), "--fleet", "32"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["report", str(run)])
    assert res.exit_code == 0, res.output
    for f in ("training_curve.png", "trajectories.png", "fleet.png", "frequency.png"):
        assert (run / "figures" / f).stat().st_size > 5000, f
