"""The MuJoCo black-box plant: names, bounds and equilibria from the model, a pure batched step,
per-member physical parameters against models written with those values, the finite-difference
linearization against MuJoCo's own, refusals, and one ES training iteration."""

from __future__ import annotations

import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

from e2eqp_cli.config import load_spec
from e2eqp_cli.errors import SpecError
from e2eqp_cli.plants import make_plant

ROOT = Path(__file__).resolve().parents[2]
XML = ROOT / "specs" / "models" / "cartpole.xml"
SPEC = ROOT / "specs" / "mujoco_cartpole.yaml"


def plant(**kw):
    return make_plant("mujoco", {"model": str(XML), "frame_skip": 2, **kw})


def variant(tmp_path, old: str, new: str, name="v.xml") -> Path:
    text = XML.read_text()
    assert old in text
    p = tmp_path / name
    p.write_text(text.replace(old, new))
    return p


def states(M=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return 0.3 * torch.randn(M, 4, generator=g, dtype=torch.float64), 3.0 * torch.randn(M, 1, generator=g, dtype=torch.float64)


def test_names_bounds_and_operating_points_come_from_the_model():
    p = plant()
    assert p.state_names == ("slider", "hinge", "slider_dot", "hinge_dot") and p.input_names == ("force",)
    assert p.nw == 0 and p.dt == pytest.approx(0.02)
    lo, hi = p.input_bounds()
    assert lo.tolist() == [-20.0] and hi.tolist() == [20.0]
    assert set(p.randomizable) >= {"cart_mass", "pole_mass", "hinge_damping", "slider_frictionloss", "pole_friction"}
    x0, u0 = p.operating_point("upright")
    assert torch.allclose(p.step(x0[None], u0[None])[0], x0, atol=1e-12)
    xd, _ = p.operating_point("down")
    assert xd[1] == pytest.approx(np.pi)
    assert not torch.allclose(p.step(torch.tensor([[0.0, 0.1, 0, 0]]), torch.zeros(1, 1)), torch.tensor([[0.0, 0.1, 0, 0]]))


def test_step_is_pure_batched_and_matches_mujoco_directly():
    p = plant()
    x, u = states()
    a, b = p.step(x, u), p.step(x, u)
    assert torch.equal(a, b) and a.shape == (3, 4) and a.dtype == torch.float64
    assert torch.equal(p.step(x[1:2], u[1:2]), a[1:2])  # independent of the other members
    m = mujoco.MjModel.from_xml_path(str(XML))
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.ctrl[:] = x[2, :2].numpy(), x[2, 2:].numpy(), u[2].numpy()
    mujoco.mj_step(m, d)
    mujoco.mj_step(m, d)
    assert np.allclose(a[2, :2].numpy(), d.qpos, rtol=0, atol=1e-12) and np.allclose(a[2, 2:].numpy(), d.qvel, rtol=0, atol=1e-12)


def test_per_member_parameters_equal_models_written_with_them(tmp_path):
    """pole_mass 0.5 for one member equals the MJCF with the pole geom's mass 0.5 (MuJoCo computes
    that body's inertia from the geom: our scaling must give the same); damping likewise."""
    p = plant()
    x, u = states(2)
    heavy = make_plant("mujoco", {"model": str(variant(tmp_path, 'size="0.02" mass="0.2"', 'size="0.02" mass="0.5"')), "frame_skip": 2})
    damped = make_plant("mujoco", {"model": str(variant(tmp_path, 'damping="0.01"', 'damping="0.3"', "d.xml")), "frame_skip": 2})
    got = p.step(x, u, p={"pole_mass": torch.tensor([0.5, 0.2], dtype=torch.float64)})
    assert torch.allclose(got[0], heavy.step(x[:1], u[:1])[0], rtol=0, atol=1e-12)
    assert torch.allclose(got[1], p.step(x[1:], u[1:])[0], rtol=0, atol=1e-12)
    assert not torch.allclose(got[0], p.step(x[:1], u[:1])[0])
    assert torch.allclose(p.step(x, u, p={"hinge_damping": 0.3}), damped.step(x, u), rtol=0, atol=1e-12)
    # nominal values are restored after a randomized step, and params set the nominal value
    assert p.model.body_mass[2] == pytest.approx(0.2)
    assert torch.allclose(plant(pole_mass=0.5).step(x[:1], u[:1]), heavy.step(x[:1], u[:1]), rtol=0, atol=1e-12)


def test_linearize_matches_mujoco_transition_fd(tmp_path):
    """Our central differences of the step against mjd_transitionFD (which needs a non-RK4
    integrator: an Euler variant of the model, one mj_step per period)."""
    p = make_plant("mujoco", {"model": str(variant(tmp_path, 'integrator="RK4"', 'integrator="Euler"'))})
    x0, u0 = torch.tensor([0.1, 0.3, -0.2, 0.5], dtype=torch.float64), torch.tensor([2.0], dtype=torch.float64)
    A, B, Bw = p.linearize(x0, u0)
    m = p.model
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.ctrl[:] = x0[:2].numpy(), x0[2:].numpy(), u0.numpy()
    Am, Bm = np.zeros((4, 4)), np.zeros((4, 1))
    mujoco.mjd_transitionFD(m, d, 1e-6, True, Am, Bm, None, None)
    assert np.allclose(A.numpy(), Am, atol=1e-7) and np.allclose(B.numpy(), Bm, atol=1e-7)
    assert Bw.shape == (4, 0)
    assert not np.allclose(Am, np.eye(4), atol=1e-3)


def test_refusals(tmp_path, monkeypatch):
    with pytest.raises(SpecError, match=r"plant\.params\.hinged_damping: `cartpole\.xml` has no such parameter; randomizable: .*Did you mean `hinge_damping`\?"):
        plant(hinged_damping=0.1)
    with pytest.raises(ValueError, match=r"unknown parameter `stiffness`"):
        plant(stiffness=1.0)
    with pytest.raises(SpecError, match=r"no such MJCF file"):
        make_plant("mujoco", {"model": str(tmp_path / "none.xml")})
    with pytest.raises(SpecError, match=r"train\.gradient\.kind.*black box.*allowed: analytic \(differentiable plants\), es, spsa"):
        load_spec(SPEC, ["train.gradient={kind: analytic}"])
    with pytest.raises(SpecError, match=r"randomize\.hinge_damping.*reaches -1, outside the physical range.*>= 0"):
        load_spec(SPEC, ["plant.randomize.hinge_damping={uniform: [-1, 1]}"])
    with pytest.raises(SpecError, match=r"cannot randomize `pole_mas`; allowed: <body>_mass"):
        load_spec(SPEC, ["plant.randomize.pole_mas=0.3"])
    monkeypatch.setitem(sys.modules, "mujoco", None)
    with pytest.raises(SpecError, match=r"needs the mujoco package.*pip install 'e2eqp-cli\[mujoco\]'"):
        plant()


def test_one_es_iteration_through_mujoco(tmp_path):
    import json

    from e2eqp_cli.train import run_training

    ls = load_spec(SPEC, ["train.iterations=1", "train.plants=2", "objective.horizon=10", "policy.horizon=5",
                          "train.gradient={kind: es, pairs: 1, sigma: 0.1}", "log.rollouts=1"])
    res = run_training(ls, tmp_path)
    row = json.loads((res.run_dir / "metrics.jsonl").read_text().splitlines()[0])
    assert row["sim_steps"] == 3 * 2 * 10 and np.isfinite(row["grad_norm"]) and row["grad_norm"] > 0


def test_eval_of_a_run_directory_finds_the_model(tmp_path, monkeypatch):
    """The resolved spec of a run names the run's own copy of the model file (relative to the run
    directory): `e2eqp eval RUN` works from anywhere, after the run directory was moved."""
    import shutil

    from typer.testing import CliRunner

    from e2eqp_cli.cli import app
    from e2eqp_cli.train import run_training

    monkeypatch.chdir(ROOT)  # a spec given by a relative path, as on the command line
    ls = load_spec("specs/mujoco_cartpole.yaml", ["train.iterations=0", "train.plants=2", "objective.horizon=5", "eval.horizon=5", "log.rollouts=0"])
    res = run_training(ls, tmp_path / "runs")
    monkeypatch.chdir(tmp_path)
    model = [ln for ln in (res.run_dir / "resolved.yaml").read_text().splitlines() if "model:" in ln][0]
    assert model.split("model:")[1].strip() == "models/cartpole.xml" and (res.run_dir / "models" / "cartpole.xml").is_file()  # the run's copy (#17)
    moved = shutil.copytree(res.run_dir, tmp_path / "moved")
    out = CliRunner().invoke(app, ["eval", str(moved), "--fleet", "4"])
    assert out.exit_code == 0, out.output
