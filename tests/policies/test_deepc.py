"""DeePC: data checks, equivalence with model-based MPC on an LTI plant, Clarabel, gradcheck."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from policy_helpers import random_lti, ref_solve
from torch.func import functional_call

from e2eqp_cli.errors import SpecError
from e2eqp_cli.policies import make_policy
from e2eqp_cli.policies.deepc import DeePCSpec as DeePCPolicy
from e2eqp_cli.policies.mpc import MPCSpec as MPCPolicy


def deepc(plant, **kw):
    extra = {k: kw.pop(k) for k in ("obs_kind", "history") if k in kw}
    return make_policy(DeePCPolicy(structure="deepc", **kw), plant, base_dir=".", obs_kind=extra.get("obs_kind", "history"),
                       history=extra.get("history"))


def histories(plant, T_ini, M, seed=0):
    """obs_t = [u_{t−T..t−1}, y_{t−T+1..t}] and x_t, from random x_{t−T} and inputs."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(M, plant.nx, generator=g, dtype=torch.float64)
    us, ys = [], []
    for _ in range(T_ini):
        u = 0.5 * torch.randn(M, plant.nu, generator=g, dtype=torch.float64)
        x = plant.step(x, u)
        us.append(u)
        ys.append(plant.output(x))
    return torch.cat([torch.cat(us, 1), torch.cat(ys, 1)], 1), x


def test_data_report_and_hankel_shapes():
    plant = random_lti(3, 2, seed=5)
    pol = deepc(plant, T_ini=3, horizon=4, data={"length": 80})
    d = pol.data_report
    assert d["columns"] == 80 - 7 + 1 and d["data_rank"] == d["lti_rank"] == 7 * 2 + 3
    assert pol.Up.shape == (6, 74) and pol.Yf.shape == (12, 74) and pol.n_obs == 3 * (2 + 3)
    assert "Hankel columns" in pol.describe()


@pytest.mark.parametrize("bounds", [None, {"lo": [-0.3, -0.3], "hi": [0.3, 0.3]}])
def test_reproduces_model_based_mpc(bounds):
    plant = random_lti(3, 2, seed=5)
    Q, R = [1.0, 2.0, 0.5], [0.3, 1.5]
    # σ_y relaxes the initial condition: the error is O(1/λ_y) + O(λ_g); a large λ_y makes H
    # ill-conditioned, so ask the solver for tighter residuals
    dp = deepc(plant, T_ini=3, horizon=6, Q=Q, R=R, lambda_g=1e-9, lambda_y=1e6, data={"length": 120},
               input_bounds=bounds)
    dp.solver_options = {"tol": 1e-12}
    mp = make_policy(MPCPolicy(structure="mpc", horizon=6, cost={"Q": Q, "R": R, "P": "Q"}, input_bounds=bounds),
                     plant, base_dir=".")
    obs, x = histories(plant, 3, 8)
    ud, info = dp(obs)
    um, _ = mp(x)
    assert (info.status == 0).all()
    if bounds:
        assert (um.abs() > 0.3 - 1e-9).any() and (um.abs() < 0.29).any()
    assert torch.allclose(ud, um, atol=1e-5, rtol=0), (ud - um).abs().max()


def test_build_matches_cvxpy():
    plant = random_lti(2, 1, seed=6)
    pol = deepc(plant, T_ini=2, horizon=4, data={"length": 40}, input_bounds={"lo": [-0.2], "hi": [0.2]}, lambda_g=0.1)
    obs, _ = histories(plant, 2, 6)
    obs = 2 * obs
    d = pol.build(obs)
    z = ref_solve(d)
    u = pol.readout(z)
    assert (u.abs() > 0.2 - 1e-7).any()
    form = pol.to_cvxpy()
    assert form.problem.is_dpp()
    for i in range(6):
        assert np.allclose(form.solve(obs[i].numpy()), z[i].numpy(), atol=1e-6)


def test_gradcheck():
    plant = random_lti(2, 1, seed=6)
    pol = deepc(plant, T_ini=2, horizon=3, data={"length": 30}, input_bounds={"lo": [-0.2], "hi": [0.2]}, lambda_g=0.1)
    obs, _ = histories(plant, 2, 12)
    obs = obs * torch.linspace(0.05, 2.0, 12, dtype=torch.float64)[:, None]
    z, info = pol.solve(obs)
    d = pol.build(obs)
    g = (d.G @ z.detach().T).T - d.h
    ok = ((g.abs() > 1e-5) | (info.lam > 1e-5)).all(1)
    act = info.active.any(1)
    pick = torch.cat([torch.nonzero(ok & act).flatten()[:1], torch.nonzero(ok & ~act).flatten()[:1]])
    assert len(pick) == 2
    names = [k for k, p in pol.named_parameters() if p.requires_grad]
    assert set(names) == {"Qw.log_diag", "Rw.log_diag", "log_lambda_g", "log_lambda_y"}
    p0 = [dict(pol.named_parameters())[k].detach().clone().requires_grad_() for k in names]
    xs = obs[pick]
    f = lambda *ps: functional_call(pol, dict(zip(names, ps, strict=False)), (xs,))[0]  # noqa: E731
    assert torch.autograd.gradcheck(f, p0, atol=1e-6)


def test_noise_fills_the_rank():
    plant = random_lti(2, 1, seed=6)
    pol = deepc(plant, T_ini=2, horizon=3, data={"length": 40, "noise_std": 0.01, "excitation": "gaussian"})
    assert pol.data_report["data_rank"] > pol.data_report["lti_rank"]


def test_errors():
    plant = random_lti(3, 2, seed=5)
    with pytest.raises(SpecError, match=r"policy.data.length = 20 is too short.*at least 38 samples"):
        deepc(plant, T_ini=3, horizon=7, data={"length": 20})
    with pytest.raises(SpecError, match="not `state`"):
        deepc(plant, obs_kind="state")
    with pytest.raises(SpecError, match=r"estimator.T_ini \(5\) must equal policy.T_ini \(4\)"):
        deepc(plant, history=5)
    with pytest.raises(SpecError, match="policy.reference: expected 3 values"):
        deepc(plant, reference=[1.0])
    with pytest.raises(SpecError, match="`lambda` is not a parameter of the deepc policy"):
        deepc(plant, learn=["lambda"])

    class Flat:  # an input channel with no effect and a constant output cannot excite anything
        nx, nu, ny, name = 1, 1, 1, "flat"

        def step(self, x, u, w=None, p=None):
            return float("nan") * x

        def output(self, x):
            return x

    with pytest.raises(SpecError, match="exciting experiment diverged"):
        deepc(Flat(), T_ini=1, horizon=1, data={"length": 20})


def test_rank_deficient_data(monkeypatch):
    import e2eqp_cli.policies.deepc as mod

    plant = random_lti(2, 1, seed=6)
    monkeypatch.setattr(mod, "excite", lambda plant, data, dtype: (np.ones((data.length, 1)), np.ones((data.length, 2))))
    with pytest.raises(SpecError, match=r"not persistently exciting of order 7 \(Hankel rank 1 < 7\).*policy.data.length"):
        deepc(plant, T_ini=2, horizon=3, data={"length": 40})
    with pytest.raises(SpecError, match="features are not supported"):
        deepc(plant, features=["x0"])
