"""Lander experiment (§IV-A): the rigid reduced model, the pose, input bounds in closed loop, the
landing metrics, the shared fleet of the two specs, the figure helpers and the eval MCAP."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from e2eqp_cli.assemble import build_experiment
from e2eqp_cli.config import load_spec, resolved_yaml
from e2eqp_cli.errors import ShapeError, SpecError
from e2eqp_cli.experiments import lander as lx
from e2eqp_cli.plants import make_plant
from e2eqp_cli.qp import solve_qp
from e2eqp_cli.rollout import rollout
from e2eqp_cli.sampling import sample_batch

F64 = torch.float64
SPECS = Path(__file__).resolve().parents[2] / "specs"


def _load(name, overrides=()):
    return load_spec(SPECS / name, list(overrides))


# ------------------------------------------------------------------ plant: reduced model, pose
def test_reduced_rigid_model_matches_rigid_model_and_finite_differences():
    plant = make_plant("lander", {})
    red = plant.reduced_model("rigid")
    assert tuple(red.state_names) == ("y", "z", "phi", "y_dot", "z_dot", "phi_dot")
    x0, u0 = plant.operating_point("hover")
    A, B, Bw = red.linearize(x0[list(plant._RIGID)], u0)
    A2, B2 = plant.rigid_model()
    torch.testing.assert_close(A, A2, rtol=0, atol=1e-12)
    torch.testing.assert_close(B, B2, rtol=0, atol=1e-12)
    # central differences of rigid_step away from hover (tilted, off-hover thrust)
    xr = torch.tensor([1.0, 20.0, 0.1, 0.5, -1.0, 0.02], dtype=F64)
    u = torch.tensor([4000.0, 0.05], dtype=F64)
    A3, B3, Bw3 = red.linearize(xr, u)
    f = lambda x, uu, w: plant.rigid_step(x[None], uu[None], w[None])[0]  # noqa: E731
    w0 = torch.zeros(2, dtype=F64)
    for J, arg, h in ((A3, 0, 1e-6), (B3, 1, 1e-6), (Bw3, 2, 1e-3)):
        args = [xr, u, w0]
        cols = []
        for i in range(args[arg].numel()):
            e = torch.zeros_like(args[arg])
            e[i] = h * max(1.0, abs(float(args[arg][i])))
            ap, am = list(args), list(args)
            ap[arg], am[arg] = args[arg] + e, args[arg] - e
            cols.append((f(*ap) - f(*am)) / (2 * e[i]))
        torch.testing.assert_close(J, torch.stack(cols, 1), rtol=1e-6, atol=1e-7)  # roundoff ~ eps·|z|/h
    # the force on the CoM: Bw = dt²/(2m) on positions, dt/m on velocities (mass 2000 kg)
    assert Bw3[3, 0].item() == pytest.approx(0.1 / 2000.0, rel=1e-9)
    assert Bw3[0, 0].item() == pytest.approx(0.01 / 2 / 2000.0, rel=1e-9)


def test_reduced_model_errors():
    plant = make_plant("lander", {})
    with pytest.raises(SpecError, match=r"unknown reduced model `rigd`.*known: rigid.*Did you mean `rigid`"):
        plant.reduced_model("rigd")
    with pytest.raises(ShapeError, match=r"x0: expected shape \(6,\)"):
        plant.reduced_model("rigid").linearize(torch.zeros(8, dtype=F64), torch.zeros(2, dtype=F64))


def test_mpc_prediction_model_is_the_rigid_body_at_hover():
    exp = build_experiment(_load("lander_nominal.yaml"))
    pol = exp.policy
    A, B = exp.plant.rigid_model()
    torch.testing.assert_close(pol.A.detach(), A)
    torch.testing.assert_close(pol.B.detach(), B)
    assert pol.state_names == ["y", "z", "phi", "y_dot", "z_dot", "phi_dot"]
    assert "psi" not in pol.state_names and "psi_dot" not in pol.state_names
    assert pol.u_op.tolist() == pytest.approx([2000.0 * 1.62, 0.0])
    assert pol.u_lo.tolist() == pytest.approx([800.0, -math.radians(10)])
    assert pol.u_hi.tolist() == pytest.approx([8000.0, math.radians(10)])


def test_pose_is_a_rotation_about_world_y_by_phi():
    plant = make_plant("lander", {})
    phi = torch.tensor([-0.7, -0.1, 0.0, 0.3, 1.2], dtype=F64)
    x = torch.zeros(5, 8, dtype=F64)
    x[:, 0], x[:, 1], x[:, 2], x[:, 3] = torch.arange(5.0), 10 + torch.arange(5.0), phi, 0.4
    p = plant.pose(x)
    assert p.shape == (5, 7)
    torch.testing.assert_close(p[:, 0], x[:, 0])
    torch.testing.assert_close(p[:, 1], torch.zeros(5, dtype=F64))
    torch.testing.assert_close(p[:, 2], x[:, 1])
    q = p[:, 3:]
    torch.testing.assert_close(q.norm(dim=1), torch.ones(5, dtype=F64))
    # rotate the body z-axis (0, 0, 1) by each quaternion: must give the plant's body axis (sin φ, 0, cos φ)
    qx, qy, qz, qw = q.unbind(1)
    bx = 2 * (qx * qz + qw * qy)
    by = 2 * (qy * qz - qw * qx)
    bz = 1 - 2 * (qx**2 + qy**2)
    torch.testing.assert_close(torch.stack((bx, by, bz), 1), torch.stack((phi.sin(), 0 * phi, phi.cos()), 1))
    with pytest.raises(ShapeError, match=r"expected shape \(M, 8\)"):
        plant.pose(torch.zeros(3, 6, dtype=F64))


# ------------------------------------------------------------------ closed loop: input bounds
def test_input_bounds_never_violated_in_closed_loop_rollouts():
    """Aggressive weights and large dispersions drive both inputs onto both bounds; the applied
    inputs must still lie within [800, 8000] N × [−10°, 10°] at every step of every rollout.
    (Before the MPC readout projected onto the box, the QP's relative tolerance let the gimbal
    exceed its bound by up to 4.7e-6 rad here: thrust rows in N set the residual's scale.)"""
    ls = _load("lander_dr.yaml", [
        "policy.cost.Q=[1.0, 1.0, 100.0, 10.0, 10.0, 10.0]", "policy.cost.R=[1.0e-9, 0.01]",
        "objective.horizon=40",
    ])
    exp = build_experiment(ls)
    init = ls.spec.initial_state.model_copy(deep=True)
    from e2eqp_cli.config.types import _parse_distribution as dist

    init.states.update({"y": dist({"uniform": [-40, 40]}), "phi": dist({"uniform": [-0.3, 0.3]}),
                        "z_dot": dist({"uniform": [-8, 4]}), "phi_dot": dist({"uniform": [-0.3, 0.3]})})
    batch = sample_batch(ls.spec, exp.plant, n_plants=48, n_rollouts=1, T=40, gen=torch.Generator().manual_seed(3),
                         init=init, randomize={k: dist(v) for k, v in {
                             "slosh_mass": {"uniform": [500, 1500]}, "slosh_length": {"uniform": [0.15, 1.2]},
                             "slosh_damping_ratio": {"uniform": [0.0, 0.25]}}.items()})
    with torch.no_grad():
        traj = rollout(exp.plant, exp.policy, exp.estimator, batch, 40)
    assert not bool(traj.failed.any()) and bool((traj.qp_status == 0).all())
    lo, hi = exp.plant.input_bounds()
    u = traj.u
    tol = 1e-7 * (1 + hi.abs())
    assert bool((u >= lo - tol).all()) and bool((u <= hi + tol).all())
    # the test means something only if every bound was reached (active constraints)
    at_lo = (u - lo).abs() <= tol
    at_hi = (hi - u).abs() <= tol
    assert at_lo[..., 0].any() and at_hi[..., 0].any() and at_lo[..., 1].any() and at_hi[..., 1].any()
    # and the same QP without the bounds would have asked for more than the actuators give
    d = exp.policy.build(batch.x0)
    z_free = solve_qp(d.H, d.q)
    u_free = z_free[:, :2] + exp.policy.u_op  # the raw first input of the unconstrained QP
    assert bool(((u_free < lo) | (u_free > hi)).any())


# ------------------------------------------------------------------ the two specs and the fleet
def _resolved(name):
    return yaml.safe_load(resolved_yaml(_load(name).spec))


def test_specs_differ_only_in_the_slosh_randomization():
    nom, dr = _resolved("lander_nominal.yaml"), _resolved("lander_dr.yaml")
    for d in (nom, dr):
        d.pop("name"), d.pop("description")
    assert nom["plant"].pop("randomize") == {}
    assert set(dr["plant"].pop("randomize")) == {"slosh_mass", "slosh_length", "slosh_damping_ratio"}
    assert nom == dr
    assert nom["policy"]["input_bounds"]["from_plant"] is True
    assert nom["policy"]["learn"] == ["Q", "R", "P"]


def test_specs_land_on_the_ground_with_the_touchdown_loss():
    for name in ("lander_nominal.yaml", "lander_dr.yaml"):
        s = _load(name).spec
        assert s.plant.params["ground_contact"] is True and s.plant.params["fixed_total_mass"] is True
        assert s.objective.loss.kind == "touchdown" and s.eval.metrics == ["landing"]


def test_both_controllers_are_evaluated_on_the_same_fleet_wider_than_training():
    batches = {}
    for name in ("lander_nominal.yaml", "lander_dr.yaml"):
        ls = _load(name)
        s = ls.spec
        plant = make_plant("lander", s.plant.params)
        batches[name] = sample_batch(s, plant, n_plants=64, n_rollouts=1, T=2, gen=torch.Generator().manual_seed(s.eval.seed),
                                     randomize=s.eval.randomize, init=s.eval.initial_state, plant_sampling="random")
    a, b = batches.values()
    torch.testing.assert_close(a.x0, b.x0, rtol=0, atol=0)
    assert a.p.keys() == b.p.keys() == {"slosh_mass", "slosh_length", "slosh_damping_ratio"}
    for k in a.p:
        torch.testing.assert_close(a.p[k], b.p[k], rtol=0, atol=0)
    dr = _load("lander_dr.yaml").spec
    for k, d in dr.plant.randomize.items():
        lo, hi = d.support
        elo, ehi = dr.eval.randomize[k].support
        assert elo <= lo and ehi >= hi, k
    for k, d in dr.initial_state.states.items():
        lo, hi = d.support
        elo, ehi = dr.eval.initial_state.states[k].support
        assert elo <= lo and ehi >= hi, k


# ------------------------------------------------------------------ figure helpers, eval MCAP
def test_fraction_within_and_worst_ratio():
    e = np.array([0.5, 0.1, 2.0, 1.0])
    np.testing.assert_allclose(lx.fraction_within(e, [0.05, 0.1, 0.99, 1.0, 5.0]), [0.0, 0.25, 0.5, 0.75, 1.0])
    assert lx.worst_ratio(np.array([0.2, 0.5]), np.array([3.0, 1.5])) == pytest.approx(0.5 / 3.0)


def test_plot_landing_writes_a_png(tmp_path):
    g = np.random.default_rng(0)
    p = lx.plot_landing({"nominal": g.exponential(0.1, 300), "dr": g.exponential(0.05, 300)}, tmp_path / "f.png")
    assert p.exists() and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_eval_writes_mcap_with_a_pose_per_step(tmp_path):
    from e2eqp_cli.evaluate import run_evaluation
    from e2eqp_cli.logs.mcap import read_mcap

    res = run_evaluation(SPECS / "lander_nominal.yaml", tmp_path, untrained=True, fleet=6,
                         overrides=["objective.horizon=6", "log.rollouts=2"])
    s = res.summary
    assert s["fleet"] == 6 and s["experiment"]["constraints_held_fraction"] == 1.0
    assert set(s["experiment"]) >= {"fraction_within_0.5m", "fraction_within_10m", "landed_fraction", "not_landed"}
    for k in ("landing_error", "touchdown_speed", "touchdown_tilt", "landed", "miss_at_T"):
        assert set(s["metrics"][k]) >= {"mean", "median", "p95", "p99", "max"}, k
    assert s["experiment"]["not_landed"] == list(range(6))  # 0.6 s from 30–50 m: nobody down yet
    np.testing.assert_allclose(res.per_rollout["landing_error"], res.per_rollout["miss_at_T"], rtol=0, atol=0)
    back = read_mcap(s["mcap"])
    poses = [t for t in back["topics"] if t.endswith("/pose")]
    assert sorted(poses) == ["/rollout/eval/0/pose", "/rollout/eval/1/pose"]
    assert all(back["schemas"][t] == "foxglove.PoseInFrame" for t in poses)
    rec = back["topics"]["/rollout/eval/0/pose"]
    assert rec["position"].shape == (7, 3) and rec["orientation"].shape == (7, 4)
    np.testing.assert_allclose(np.linalg.norm(rec["orientation"], axis=1), 1.0)
    st = back["topics"]["/rollout/eval/0/state"]
    np.testing.assert_allclose(rec["position"][:, 0], st["y"])
    np.testing.assert_allclose(rec["position"][:, 2], st["z"])


def test_experiment_module_contract():
    assert lx.NAME == "lander" and lx.TITLE and callable(lx.reproduce)


@pytest.mark.slow
def test_reproduce_quick(tmp_path):
    from e2eqp_cli.reproduce import Context

    ctx = Context(out_dir=tmp_path, quick=True, force=True)
    out = lx.reproduce(ctx)
    assert all(Path(f).exists() for f in out["figures"])
    assert out["claims"][3]["holds"] is True  # input bounds
    assert "max_DR / max_nominal" in out["claims"][0]["measured"] and "pooled over fleet seeds" in out["claims"][0]["measured"]
    assert "free-flight plant" in out["notes"]


def test_nominal_slosh_counterfactual(tmp_path):
    """Same fleet with the slosh parameters reset to nominal: with no fleet dispersion it is the fleet
    itself (bitwise), with the dispersion it changes the errors, and the counterfactual fleet is the
    nominal plant flown from the same initial states (an independent rollout of those x0)."""
    over = ["objective.horizon=15", "policy.horizon=4"]

    def run_dir(name, extra):
        d = tmp_path / name
        d.mkdir()
        (d / "resolved.yaml").write_text(resolved_yaml(_load("lander_nominal.yaml", over + extra).spec))
        return d

    e, e0 = lx.nominal_slosh_counterfactual(run_dir("plain", ["eval.randomize={}"]), 6)
    np.testing.assert_array_equal(e, e0)
    e, e0 = lx.nominal_slosh_counterfactual(run_dir("wide", []), 6)
    assert e.shape == e0.shape == (6,) and not np.allclose(e, e0)
    ls = _load("lander_nominal.yaml", over)
    exp = build_experiment(ls)
    from e2eqp_cli.evaluate import evaluate_experiment

    _, _, b = evaluate_experiment(exp, fleet=6, seed=ls.spec.eval.seed, T=1)
    b2 = sample_batch(ls.spec, exp.plant, n_plants=6, n_rollouts=1, T=15, gen=torch.Generator().manual_seed(0),
                      randomize={}, init=ls.spec.eval.initial_state, plant_sampling="random")
    b2.x0 = b.x0
    with torch.no_grad():
        tr = rollout(exp.plant, exp.policy, exp.estimator, b2, 15)
    np.testing.assert_allclose(e0, tr.x[-1, :, 0].abs().numpy(), rtol=0, atol=1e-9)


def test_validation_curve_replays_the_trained_theta(tmp_path):
    """θ after i steps, replayed from a longer run's metrics rows, scores on the fixed validation
    data exactly as the checkpoint of a run trained for i iterations (constant lr: a prefix)."""
    from e2eqp_cli.assemble import load_trained
    from e2eqp_cli.evaluate import evaluate_experiment, landing_metrics
    from e2eqp_cli.objective import batch_loss
    from e2eqp_cli.train import run_training

    over = ["objective.horizon=12", "policy.horizon=4", "train.plants=2", "log.rollouts=0", "train.checkpoint_every=1"]
    long = run_training(_load("lander_dr.yaml", over + ["train.iterations=3"]), tmp_path / "a").run_dir
    short = run_training(_load("lander_dr.yaml", over + ["train.iterations=1"]), tmp_path / "b").run_dir
    assert sorted(lx.theta_history(long)) == [0, 1, 2, 3]
    rows = lx.validation_curve(long, [0, 1, 3, 7], plants=3, fleet=5)
    assert [r["iteration"] for r in rows] == [0, 1, 3]  # 7 was never reached
    ls, exp = load_trained(short)
    batch = sample_batch(ls.spec, exp.plant, n_plants=3, n_rollouts=1, T=12, gen=torch.Generator().manual_seed(lx.VAL_SEED))
    with torch.no_grad():
        L = float(batch_loss(exp, batch, 12)[0])
        traj, _, _ = evaluate_experiment(exp, fleet=5, seed=lx.VAL_FLEET_SEED)
    e = landing_metrics(exp, traj, ls.spec)[0]["landing_error"]
    assert rows[1]["val_loss"] == pytest.approx(L, rel=1e-12)
    assert rows[1]["fleet_max"] == pytest.approx(float(np.max(e)), rel=1e-12)
    assert rows[0]["val_loss"] != pytest.approx(L, rel=1e-3)  # θ did move
