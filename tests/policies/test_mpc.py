"""MPC: Riccati closed forms, agreement with the cvxpy statement, gradients, warm starts, errors."""

from __future__ import annotations

import control
import numpy as np
import pytest
import torch
from policy_helpers import LinPlant, double_integrator, random_lti, ref_solve
from torch.func import functional_call

from e2eqp_cli.errors import SpecError
from e2eqp_cli.policies import make_policy
from e2eqp_cli.policies.mpc import MPCSpec as MPCPolicy


def mpc(plant, obs_kind="state", **kw):
    return make_policy(MPCPolicy(structure="mpc", **kw), plant, obs_kind=obs_kind, base_dir=".")


def riccati_gain(A, B, Q, R, P, N):
    """K_0 of the finite-horizon LQR Σ_{k<N} x'Qx + u'Ru + x_N'P x_N (backward recursion)."""
    for _ in range(N):
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ (A - B @ K)
    return K


def test_unconstrained_equals_finite_horizon_riccati():
    plant = random_lti(4, 2, seed=1)
    A, B = plant.A.numpy(), plant.B.numpy()
    Q, R, P = np.diag([1.0, 2.0, 0.5, 3.0]), np.diag([0.3, 1.5]), np.diag([4.0, 1.0, 2.0, 1.0])
    pol = mpc(plant, horizon=7, cost={"Q": Q.diagonal().tolist(), "R": R.diagonal().tolist(), "P": P.diagonal().tolist()})
    K = riccati_gain(A, B, Q, R, P, 7)
    x = torch.randn(5, 4, dtype=torch.float64)
    d = pol.build(x)
    assert d.G is None and d.H.shape == (14, 14)
    z = torch.linalg.solve(d.H, -d.q.T).T  # unconstrained: the KKT system is H z = −q
    u = pol.readout(z)
    assert np.allclose(u.detach().numpy(), -x.numpy() @ K.T, atol=1e-8, rtol=0)


def test_dare_terminal_gives_lqr_gain():
    plant = double_integrator()
    pol = mpc(plant, horizon=4, cost={"Q": [1.0, 0.5], "R": 0.2, "P": "dare"})
    K_lqr, _, _ = control.dlqr(plant.A.numpy(), plant.B.numpy(), np.diag([1.0, 0.5]), 0.2)
    x = torch.randn(6, 2, dtype=torch.float64)
    d = pol.build(x)
    u = pol.readout(torch.linalg.solve(d.H, -d.q.T).T)
    assert np.allclose(u.detach().numpy(), -x.numpy() @ np.asarray(K_lqr).T, atol=1e-8, rtol=0)


def test_unconstrained_forward_equals_riccati():
    plant = random_lti(3, 2, seed=2)
    Q, R = np.diag([1.0, 2.0, 0.5]), np.diag([0.3, 1.5])
    pol = mpc(plant, horizon=6, cost={"Q": [1.0, 2.0, 0.5], "R": [0.3, 1.5], "P": "Q"})
    K = riccati_gain(plant.A.numpy(), plant.B.numpy(), Q, R, Q, 6)
    x = torch.randn(8, 3, dtype=torch.float64)
    u, info = pol(x)
    assert info is None or (info.status == 0).all()
    assert np.allclose(u.detach().numpy(), -x.numpy() @ K.T, atol=1e-8, rtol=0)


def constrained(learn=None, seed=3, **kw):
    plant = random_lti(3, 2, seed=seed, op={"trim": ([0.2, 0.0, -0.1], [0.1, -0.2])})
    return plant, mpc(
        plant, horizon=5, model={"operating_point": "trim"},
        cost={"Q": [1.0, 2.0, 0.5], "R": [0.3, 1.5], "P": "dare"},
        input_bounds={"lo": [-0.5, -0.4], "hi": [0.6, 0.3]},
        state_bounds={"states": ["x0", "x2"], "lo": [-0.4, -1.0], "hi": [0.5, 0.6], "slack_weight": 10.0},
        learn=learn, **kw,
    )


def test_constrained_build_matches_cvxpy():
    plant, pol = constrained()
    x = 1.5 * torch.randn(12, 3, dtype=torch.float64)
    d = pol.build(x)
    assert d.H.ndim == 2 and d.G.ndim == 2 and d.h.shape == (12, pol.m)
    z = ref_solve(d)
    form = pol.to_cvxpy()
    assert form.problem.is_dpp()
    for i in range(12):
        assert np.allclose(form.solve(x[i].numpy()), z[i].numpy(), atol=1e-6)
    slack = (d.G @ z.T).T - d.h
    act = slack > -1e-7
    assert act[:, : pol.m_input].any() and act[:, pol.m_input: pol.m - pol.nb].any()  # both kinds active
    assert (z[:, -pol.nb:] > 1e-6).any()  # some state bound is violated: slack in use


def test_constrained_forward_matches_cvxpy_and_gradcheck():
    plant, pol = constrained(learn=["Q", "R", "P", "B"])
    x = 1.5 * torch.randn(12, 3, dtype=torch.float64)
    z, info = pol.solve(x)
    assert (info.status == 0).all()
    assert torch.allclose(z, ref_solve(pol.build(x)), atol=1e-6)
    # gradcheck at members with active and inactive constraints, strictly complementary
    d = pol.build(x)
    g = (d.G @ z.detach().T).T - d.h
    ok = ((g.abs() > 1e-5) | (info.lam > 1e-5)).all(1) & info.active.any(1) & (~info.active).any(1)
    pick = torch.nonzero(ok).flatten()[:2]
    assert len(pick) == 2
    xs = x[pick]
    names = [k for k, p in pol.named_parameters() if p.requires_grad]
    assert set(names) == {"Qw.log_diag", "Rw.log_diag", "Pw.log_diag", "Pw.lower", "B_param"}
    p0 = [dict(pol.named_parameters())[k].detach().clone().requires_grad_() for k in names]

    def f(*ps):
        return functional_call(pol, dict(zip(names, ps, strict=False)), (xs,))[0]

    assert torch.autograd.gradcheck(f, p0, atol=1e-6)


def test_offset_free_estimate_matches_cvxpy():
    plant = double_integrator()
    pol = mpc(plant, obs_kind="estimate", horizon=6, disturbance_input=True,
              input_bounds={"lo": [-1.0], "hi": [1.0]}, reference=[1.0, 0.0])
    assert pol.n_obs == 3 and pol.nc == 1
    obs = torch.randn(6, 3, dtype=torch.float64) * torch.tensor([1.0, 1.0, 3.0], dtype=torch.float64)
    z = ref_solve(pol.build(obs))
    form = pol.to_cvxpy()
    for i in range(6):
        assert np.allclose(form.solve(obs[i].numpy()), z[i].numpy(), atol=1e-6)
    # ĉ enters: a different disturbance estimate changes the plan
    o2 = obs.clone()
    o2[:, 2] += 1.0
    assert not torch.allclose(ref_solve(pol.build(o2)), z, atol=1e-4)


def test_learned_A_condensing_matches_fixed():
    plant, fixed = constrained()
    _, learned = constrained(learn=["Q", "A"])
    x = torch.randn(4, 3, dtype=torch.float64)
    a, b = fixed.build(x), learned.build(x)
    for u, v in zip(a.as_args(), b.as_args(), strict=False):
        assert (u is None and v is None) or torch.allclose(u, v, atol=1e-12)


def test_warm_start_shift():
    plant, pol = constrained()
    N, m = pol.N, pol.m

    class Info:
        active = torch.zeros(1, m, dtype=torch.bool)

    Info.active[0, 1] = True  # step 0 of the first block, input 1 (upper)
    Info.active[0, 2 + 1] = True  # step 1, input 1
    Info.active[0, m - 1] = True  # a slack
    a = pol.next_warm_start(Info)
    assert a[0, 1] and not a[0, 3] and a[0, m - 1] and a.sum() == 2
    Info.active[:] = False
    Info.active[0, 2 * (N - 1)] = True  # last step repeats
    a = pol.next_warm_start(Info)
    assert a[0, 2 * (N - 2)] and a[0, 2 * (N - 1)]


def test_state_selection_and_model_restriction():
    plant = random_lti(4, 1, seed=4)
    pol = mpc(plant, horizon=3, model={"states": ["x1", "x3"]}, cost={"P": "Q"})
    A = plant.A.numpy()[np.ix_([1, 3], [1, 3])]
    assert np.allclose(pol.A.detach().numpy(), A) and pol.state_idx == [1, 3] and pol.n_obs == 4
    d = pol.build(torch.randn(2, 4, dtype=torch.float64))
    assert d.q.shape == (2, 3)
    txt = pol.describe()
    assert "3 variables" in txt and "x1, x3" in txt


def test_describe_mentions_blocks():
    _, pol = constrained()
    txt = pol.describe()
    assert "mpc (condensed): 12 variables" in txt and "unbatched" in txt and "slack" in txt


def test_fallback_is_operating_input():
    _, pol = constrained()
    assert torch.allclose(pol.fallback_input(3), pol.u_op.expand(3, 2))


def test_errors():
    plant = double_integrator()
    with pytest.raises(SpecError, match=r"unknown state `velo`.*Did you mean `vel`"):
        mpc(plant, model={"states": ["pos", "velo"]})
    with pytest.raises(SpecError, match="needs a disturbance estimate"):
        mpc(plant, disturbance_input=True)
    with pytest.raises(SpecError, match="not `history`"):
        mpc(plant, obs_kind="history")
    with pytest.raises(SpecError, match="not diagonal.*cholesky"):
        mpc(plant, cost={"Q": [[1.0, 0.1], [0.1, 1.0]]})
    mpc(plant, cost={"Q": [[1.0, 0.1], [0.1, 1.0]], "parametrization": "cholesky"})
    with pytest.raises(SpecError, match="must be positive definite"):
        mpc(plant, cost={"Q": [1.0, 0.0]})
    mpc(plant, cost={"Q": [1.0, 0.0]}, learn=["R"])  # a fixed PSD weight is fine
    with pytest.raises(SpecError, match="`S` is not a parameter of the mpc policy"):
        mpc(plant, learn=["S"])
    with pytest.raises(SpecError, match="policy.reference: expected 2 values"):
        mpc(plant, reference=[1.0])
    with pytest.raises(SpecError, match="lo and hi need 1 values"):
        mpc(plant, state_bounds={"states": ["pos"], "lo": [0, 1], "hi": [1]})
    with pytest.raises(SpecError, match="the model has 3 states but the plant has 2"):
        mpc(plant, model={"source": "matrices", "A": np.eye(3).tolist(), "B": [[1.0], [0.0], [0.0]]})
    with pytest.raises(SpecError, match="provides no reduced models"):
        mpc(plant, model={"reduced": "rigid"})
    with pytest.raises(SpecError, match="takes its model's states, not features"):
        mpc(plant, features=["pos"])
    with pytest.raises(SpecError, match="dare has no stabilizing solution"):
        mpc(LinPlant([[2.0, 0.0], [0.0, 1.0]], [[0.0], [1.0]]), cost={"Q": 1.0, "P": "dare"})
    with pytest.raises(SpecError, match="unknown operating point"):
        mpc(plant, model={"operating_point": "hover"})


def test_hard_state_bounds_match_cvxpy_and_hold_on_every_predicted_step():
    plant = double_integrator()
    pol = mpc(plant, horizon=20, cost={"Q": [1.0, 1.0], "R": 0.1, "P": [1.0, 1.0]},
              input_bounds={"lo": [-1.0], "hi": [1.0]},
              state_bounds={"states": ["pos"], "lo": [-1.0], "hi": [1.0], "kind": "hard"},
              reference=[1.5, 0.0])  # a set-point beyond the bound: the bound binds
    assert pol.nz == 20 and pol.ns == 0  # no slack variables
    g = torch.Generator().manual_seed(0)
    x = torch.cat([torch.rand(16, 1, generator=g, dtype=torch.float64) - 0.5,
                   1.6 * torch.rand(16, 1, generator=g, dtype=torch.float64) - 0.8], 1)
    x[0] = torch.tensor([0.7, 0.6], dtype=torch.float64)  # heads for the bound: brakes on it
    x[1] = torch.tensor([0.9, 1.0], dtype=torch.float64)  # cannot stop before p = 1 with |u| ≤ 1
    d = pol.build(x)
    z, info = pol.solve(x)
    z = z.detach()
    assert int(info.status[1]) == 2 and (info.status[[0] + list(range(2, 16))] == 0).all()  # flagged
    x, z, d.G, d.h = x[[0] + list(range(2, 16))], z[[0] + list(range(2, 16))], d.G, d.h[[0] + list(range(2, 16))]
    form = pol.to_cvxpy()
    for i in range(15):
        # the cvxpy statement (its solver's default tolerance: measured 9e-5 off the exact
        # active-set solution, to which z agrees to 1e-13)
        assert np.allclose(form.solve(x[i].numpy()), z[i].numpy(), atol=5e-4)
    assert float(info.dual_residual[[0] + list(range(2, 16))].max()) <= 1e-12
    pos = (d.G[pol.m_input:] @ z.T).T - d.h[:, pol.m_input:]  # position rows: ≤ 0
    assert float(pos.max()) <= 1e-9 and bool((pos > -1e-7).any())  # held, and active somewhere


def test_policy_solver_options_reach_the_qp():
    from e2eqp_cli.qp import SolverOptions

    plant = double_integrator()
    pol = mpc(plant, horizon=6, input_bounds={"lo": [-0.2], "hi": [0.2]},
              solver={"tol": 1e-6, "kernel": False, "threads": 1})
    assert pol.solver_options["options"] == SolverOptions(tol=1e-6, kernel=False, threads=1)
    x = torch.tensor([[1.0, 0.5], [-0.3, 0.1]], dtype=torch.float64)
    z, info = pol.solve(x)
    assert (info.status == 0).all() and float(info.dual_residual.max()) <= 1e-6
    with pytest.raises(Exception, match="max_iter"):
        mpc(plant, horizon=6, solver={"max_iter": 0})
