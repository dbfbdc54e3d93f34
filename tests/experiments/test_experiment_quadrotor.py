"""Quadrotor under wind (§IV-C): the plant ↔ Luenberger observer ↔ offset-free MPC wiring, checked
on the linear hover model against closed forms, plus the specs' Bryson weights and the metrics."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from e2eqp_cli.assemble import build_experiment
from e2eqp_cli.baselines.bryson import bryson_weights
from e2eqp_cli.config import load_spec
from e2eqp_cli.errors import SpecError
from e2eqp_cli.policies.mpc import steady_state_target

SPECS = Path(__file__).resolve().parents[2] / "specs"


def _exp(name="quadrotor_bryson10", overrides=()):
    return build_experiment(load_spec(SPECS / f"{name}.yaml", list(overrides)))


def _augmented(est):
    """Ā = [[A, E], [0, I]], C̄ = [C, 0], L̄ = [L_x; L_c], built from the estimator's buffers."""
    A, E, C = est.A.numpy(), est.E.numpy(), est.C.numpy()
    n, nc = A.shape[0], E.shape[1]
    Ab = np.block([[A, E], [np.zeros((nc, n)), np.eye(nc)]])
    Cb = np.hstack([C, np.zeros((C.shape[0], nc))])
    Lb = np.vstack([est.L_x.detach().numpy(), est.L_c.detach().numpy()])
    return Ab, Cb, Lb


def test_wiring_coordinates_match_the_hover_model():
    exp = _exp()
    plant, pol, est = exp.plant, exp.policy, exp.estimator
    A, B = plant.hover_model()
    assert pol.state_names == ["px", "py", "pz", "vx", "vy", "vz"] and pol.state_idx == [0, 1, 2, 3, 4, 5]
    assert torch.allclose(est.A, A) and torch.allclose(est.B, B) and torch.allclose(pol.A, A)
    assert torch.allclose(pol.u_op, torch.tensor([0.0, 0.0, 0.032 * 9.81], dtype=torch.float64))
    assert torch.count_nonzero(pol.x_op) == 0
    assert torch.equal(est.C, torch.eye(3, 6, dtype=torch.float64))  # y = p
    E = torch.zeros(6, 3, dtype=torch.float64)
    E[3:] = plant.dt * torch.eye(3, dtype=torch.float64)
    assert torch.equal(est.E, E) and torch.equal(pol.E, E)
    # the spec's gain shorthands: L_x = [0.5 I; 2 I], L_c = [1, 1, 1] -> I
    assert torch.equal(est.L_x.detach(), torch.cat([0.5 * torch.eye(3), 2.0 * torch.eye(3)]).double())
    assert torch.equal(est.L_c.detach(), torch.eye(3, dtype=torch.float64))
    with pytest.raises(SpecError, match=r"unknown reduced model `hovr`.*Did you mean `hover`"):
        plant.reduced_model("hovr")


def test_observer_converges_on_noise_free_linear_model():
    """Error dynamics e⁺ = (Ā − L̄C̄) e: stable eigenvalues, and the observer's error is exactly the
    matrix power applied to e₀ on the linear model with a constant disturbance acceleration."""
    est = _exp().estimator
    Ab, Cb, Lb = _augmented(est)
    F = Ab - Lb @ Cb
    rho = max(abs(np.linalg.eigvals(F)))
    assert 0.9 < rho < 0.99  # stable, and the slow mode is the disturbance (L_c = 1 per metre)
    A, B, E = est.A, est.B, est.E
    c_true = torch.tensor([1.5, -0.8, 0.3], dtype=torch.float64)  # m/s²
    x = torch.tensor([[0.2, -0.1, 0.05, 0.3, 0.0, -0.2]], dtype=torch.float64)
    s = est.init(torch.zeros(1, 9, dtype=torch.float64), x[:, :3])
    gen = torch.Generator().manual_seed(0)
    e0 = np.concatenate([(s[0, :6] - x[0]).numpy(), (s[0, 6:] - c_true).numpy()])
    errs = []
    for _ in range(400):
        u = est.u_op + 0.05 * torch.randn(1, 3, generator=gen, dtype=torch.float64)
        s = est.update(s, y=x[:, :3], u=u, y_next=None, x_next=None)
        x = x @ A.T + (u - est.u_op) @ B.T + c_true @ E.T
        errs.append(np.concatenate([(s[0, :6] - x[0]).numpy(), (s[0, 6:] - c_true).numpy()]))
    assert np.allclose(errs[-1], np.linalg.matrix_power(F, 400) @ e0, atol=1e-12)
    norms = np.linalg.norm(errs, axis=1)
    # decays at the slowest mode's rate: ρ^400 = 0.9883^400 ≈ 0.9 %
    assert norms[-1] < 0.02 * np.linalg.norm(e0) and norms[-1] < 2.0 * rho ** 400 * np.linalg.norm(e0)
    assert norms[-1] < 0.5 * norms[200] < 0.5 * norms[0]


def test_unstable_gain_diverges():
    est = _exp(overrides=["estimator.L_x=[2.5, 0.0]"]).estimator
    Ab, Cb, Lb = _augmented(est)
    assert max(abs(np.linalg.eigvals(Ab - Lb @ Cb))) > 1.0


def test_steady_state_target_double_integrator_closed_form():
    dt, c, r = 0.1, 0.7, 1.3
    A = torch.tensor([[1.0, dt], [0.0, 1.0]], dtype=torch.float64)
    B = torch.tensor([[dt * dt / 2], [dt]], dtype=torch.float64)
    E = torch.tensor([[0.0], [dt]], dtype=torch.float64)
    x_r, K_x, u_r, K_u = steady_state_target(A, B, E, torch.tensor([r, 0.0], dtype=torch.float64))
    x_s, u_s = x_r + K_x[:, 0] * c, u_r + K_u[:, 0] * c
    # v̇ = u + c = 0 -> u_s = −c; p⁺ = p + dt v + dt²/2 u = p -> v_s = dt c / 2
    assert torch.allclose(u_s, torch.tensor([-c], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(x_s, torch.tensor([r, dt * c / 2], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(A @ x_s + B @ u_s + E[:, 0] * c, x_s, atol=1e-12)


def _linear_closed_loop(exp, wind, steps):
    """The MPC + observer on the linear hover model, wind entering through the drag's ZOH column."""
    plant, pol, est = exp.plant, exp.policy, exp.estimator
    A, B, Bw = plant.reduced_model("hover").linearize()
    x = torch.zeros(1, 6, dtype=torch.float64)
    s = est.init(torch.zeros(1, 9, dtype=torch.float64), x[:, :3])
    ps = []
    with torch.no_grad():
        for _ in range(steps):
            u, info = pol(s)
            assert int(info.status[0]) == 0
            s = est.update(s, y=x[:, :3], u=u, y_next=None, x_next=None)
            x = x @ A.T + (u - pol.u_op) @ B.T + wind @ Bw.T
            ps.append(x[0, :3].clone())
    return torch.stack(ps), u[0], s[0]


def test_offset_free_mpc_zero_steady_state_error_under_constant_wind():
    exp = _exp()
    wind = torch.tensor([4.0, -3.0, 0.0], dtype=torch.float64)  # 5 m/s
    ps, u, s = _linear_closed_loop(exp, wind, 900)  # 20 s
    target = torch.tensor([1.9, 0.0, 0.0], dtype=torch.float64)
    e = (ps - target).norm(dim=1)
    # no offset: the error keeps contracting at the observer's slow mode (ρ = 0.988/step) to 0
    assert e[-1] < 2e-5 and e[-1] < 0.7 * e[-46] and e[-46] < 0.7 * e[-91]
    a = 0.01 / 0.032  # k_d / m
    # the disturbance estimate is the wind's acceleration; the tilt holds it off exactly:
    # pitch accelerates toward +x, roll toward −y (the plant's conventions)
    assert torch.allclose(s[6:], a * wind, atol=1e-4)
    assert math.isclose(float(u[1]), -a * 4.0 / 9.81, abs_tol=1e-5)
    assert math.isclose(float(u[0]), a * -3.0 / 9.81, abs_tol=1e-5)
    assert math.isclose(float(u[2]), 0.032 * 9.81, abs_tol=1e-7)


def test_nonlinear_plant_flies_toward_target_with_the_right_tilt():
    exp = _exp(overrides=["eval.horizon=45", "eval.disturbance.gust_std=0.0"])
    from e2eqp_cli.evaluate import evaluate_experiment

    traj, J, batch = evaluate_experiment(exp, fleet=1, seed=0)
    # eval.disturbance, not the training wind: the fan's 5 m/s along +x
    assert torch.equal(batch.w[:, 0], torch.tensor([5.0, 0.0, 0.0], dtype=torch.float64).expand(45, 3))
    assert float(traj.u[0, 0, 1]) > 0.05  # pitch forward: +x
    assert float(traj.x[-1, 0, 0]) > 0.3 and float(traj.x[-1, 0, 3]) > 0.5


def test_bryson_specs_state_their_rule():
    for name, dp in (("quadrotor_bryson10", 0.10), ("quadrotor_bryson5", 0.05)):
        spec = load_spec(SPECS / f"{name}.yaml").spec
        Q, R = bryson_weights([dp] * 3 + [0.5] * 3, [0.2, 0.2, 0.1])
        assert np.allclose(spec.policy.cost.Q, np.diag(Q)) and np.allclose(spec.policy.cost.R, np.diag(R))
        assert spec.train.iterations == 0 and spec.estimator.learn is False and spec.policy.learn == []
    learned = load_spec(SPECS / "quadrotor_learned.yaml").spec
    base = load_spec(SPECS / "quadrotor_bryson10.yaml").spec
    assert learned.eval == base.eval and learned.estimator.learn and set(learned.policy.learn) == {"Q", "R", "P"}


def test_tracking_metrics_on_a_synthetic_trajectory():
    from e2eqp_cli.evaluate import tracking_metrics
    from e2eqp_cli.rollout import Trajectory

    exp = _exp()
    dt = exp.plant.dt
    T = 360
    t = np.arange(T + 1) * dt
    x = np.zeros((T + 1, 2, 9))
    x[:, 0, 0] = 1.9 - 1.9 * np.exp(-t)  # reaches 10 cm at ln(19) s
    x[:, 1, 0] = 1.9 + 0.2  # never within 10 cm
    u = np.zeros((T, 2, 3))
    u[::2, 0, 1] = 0.1
    tt = lambda a: torch.as_tensor(a)  # noqa: E731
    traj = Trajectory(x=tt(x), u=tt(u), w=tt(np.zeros((T, 2, 3))), y=tt(x[:, :, :3]),
                      qp_iters=tt(np.zeros((T, 2))), qp_status=tt(np.zeros((T, 2))), failed=tt(np.zeros(2, bool)))
    per, agg = tracking_metrics(exp, traj, exp.spec)
    assert abs(per["time_to_10cm"][0] - math.log(19)) < dt and np.isnan(per["time_to_10cm"][1])
    assert np.isclose(per["steady_state_error"][1], 0.2) and agg["fraction_settled_10cm"] == 0.5
    assert np.isclose(per["control_effort"][1], 0.0) and per["control_effort"][0] > 0


@pytest.mark.slow
def test_reproduce_quick_runs_end_to_end(tmp_path):
    from e2eqp_cli.experiments import quadrotor
    from e2eqp_cli.reproduce import Context

    res = quadrotor.reproduce(Context(out_dir=tmp_path, quick=True, force=False, log=lambda s: None))
    assert [Path(f).exists() for f in res["figures"]] == [True]
    assert len(res["claims"]) == 3 and all(c["holds"] in (True, False) for c in res["claims"])
    assert all(k in res["claims"][0]["measured"] for k in ("learned", "Bryson 10 cm", "Bryson 5 cm"))
    assert torch.get_num_threads() == 1  # restored to the fixture's
