"""The `cvxpy` structure and qp/compile.py: extracted maps vs cvxpy, policy vs Clarabel, gradients, errors."""

from __future__ import annotations

from pathlib import Path

import cvxpy as cp
import numpy as np
import pytest
import torch
from policy_helpers import LinPlant, ref_solve
from torch.func import functional_call

from e2eqp_cli.errors import SpecError
from e2eqp_cli.policies import make_policy
from e2eqp_cli.policies.base import QPData
from e2eqp_cli.policies.cvxpy_qp import CvxpySpec as CvxpyPolicy
from e2eqp_cli.qp.compile import compile_qp

ASSETS = Path(__file__).parent.parent / "assets"


def plant3():
    return LinPlant(np.eye(3), np.zeros((3, 2)))


def pol(func="one_step", theta=("Fq", "fr"), observation=("x",), plant=None, **kw):
    spec = CvxpyPolicy(structure="cvxpy", problem=f"qp_problems.py:{func}", theta=list(theta),
                       observation=list(observation), **kw)
    return make_policy(spec, plant or plant3(), base_dir=ASSETS)


def test_compiled_maps_match_cvxpy_on_random_parameters():
    import importlib.util

    s = importlib.util.spec_from_file_location("qp_problems_t", ASSETS / "qp_problems.py")
    mod = importlib.util.module_from_spec(s)
    s.loader.exec_module(mod)
    prob, named, u = mod.one_step()
    params = [named["Fq"], named["fr"], named["x"]]
    c = compile_qp(prob, params)
    assert c.n >= 5 and c.m == 5 and c.p >= 3
    rng = np.random.default_rng(1)
    for _ in range(5):
        vals = [rng.standard_normal((3, 3)), rng.uniform(0.1, 1, 2), 3 * rng.standard_normal(3)]
        for p, v in zip(params, vals, strict=False):
            p.value = v
        prob.solve(solver=cp.CLARABEL)
        pi = torch.tensor(np.concatenate([v.reshape(-1) for v in vals]))
        full = slice(0, len(pi))
        H, q, G, h, E, b = (A(pi, full, None, slice(0, 0)) for A in (c.H, c.q, c.G, c.h, c.E, c.b))
        d = QPData(H, q[None], G, h, E, b)
        z = ref_solve(d)[0]
        assert np.allclose(z[c.var_slice(u)].numpy(), u.value, atol=1e-6)
        # the QP objective is cvxpy's (up to the constant term)
        zz = z.numpy()
        val = 0.5 * zz @ d.H.numpy() @ zz + d.q[0].numpy() @ zz
        assert np.isclose(val + float(prob.objective.value - val), prob.value)


def test_policy_matches_to_cvxpy_with_active_constraints():
    p = pol()
    assert set(p.learnable()) == {"Fq", "fr"} and p.n_obs == 3 and p.nu == 2
    d = p.build(torch.zeros(2, 3, dtype=torch.float64))
    assert d.H.dim() == 2 and d.G.dim() == 2  # θ-only blocks stay unbatched
    form = p.to_cvxpy()
    assert form.problem.is_dpp()
    obs = torch.randn(10, 3, dtype=torch.float64) * torch.logspace(-2, 1, 10, dtype=torch.float64)[:, None]
    u = p.readout(ref_solve(p.build(obs)))
    assert ((u.abs() > 1 - 1e-7).any(1)).any() and ((u.abs() < 0.99).all(1)).any()
    for i in range(10):
        assert np.allclose(form.solve(obs[i].numpy()), u[i].numpy(), atol=1e-6)


def test_forward_and_gradcheck():
    p = pol()
    with torch.no_grad():
        p.theta["Fq"].copy_(torch.tensor([[1.0, 0.2, 0.0], [0.0, 1.5, 0.1], [0.3, 0.0, 0.7]]))
    obs = torch.randn(16, 3, dtype=torch.float64) * torch.logspace(-2, 1, 16, dtype=torch.float64)[:, None]
    u, info = p(obs)
    assert (info.status == 0).all()
    assert torch.allclose(u, p.readout(ref_solve(p.build(obs))), atol=1e-6)
    d = p.build(obs)
    z = p.solve(obs)[0].detach()
    g = (d.G @ z.T).T - d.h
    ok = ((g.abs() > 1e-5) | (info.lam > 1e-5)).all(1)
    act = info.active.any(1)
    pick = torch.cat([torch.nonzero(ok & act).flatten()[:1], torch.nonzero(ok & ~act).flatten()[:1]])
    assert len(pick) == 2
    names = ["theta.Fq", "theta.fr"]
    p0 = [dict(p.named_parameters())[k].detach().clone().requires_grad_() for k in names]
    xs = obs[pick]
    f = lambda *ps: functional_call(p, dict(zip(names, ps, strict=False)), (xs,))[0]  # noqa: E731
    assert torch.autograd.gradcheck(f, p0, atol=1e-6)


def test_two_observed_parameters_and_scalar_theta():
    p = pol("two_observations", theta=["p"], observation=["y", "c"], plant=LinPlant(np.eye(4), np.zeros((4, 2))))
    assert p.n_obs == 4
    obs = 3 * torch.randn(6, 4, dtype=torch.float64)
    u = p.readout(ref_solve(p.build(obs)))
    expect = torch.clamp(2.0 - 0.5 * (obs[:, :2] + obs[:, 2:]), -1, 1)
    assert torch.allclose(u, expect, atol=1e-6)
    form = p.to_cvxpy()
    for i in range(6):
        assert np.allclose(form.solve(obs[i].numpy()), u[i].numpy(), atol=1e-6)
    txt = p.describe()
    assert "H: constant" in txt and "q: obs" in txt and "θ" in txt.split("depends on:")[1]


def test_errors():
    with pytest.raises(SpecError, match="not DPP"):
        pol("not_dpp", theta=["Fq"])
    with pytest.raises(SpecError, match="not a QP"):
        pol("not_qp", theta=[])
    with pytest.raises(SpecError, match="neither learned nor observed: w"):
        pol("unlisted", theta=[])
    with pytest.raises(SpecError, match="`w` has no value"):
        pol("no_value", theta=["w"])
    with pytest.raises(SpecError, match=r"must return \(cvxpy.Problem"):
        pol("bad_return", theta=[])
    with pytest.raises(SpecError, match="has no function `one_stp`.*Did you mean `one_step`"):
        pol("one_stp")
    with pytest.raises(SpecError, match="`Fqq` is not a parameter the problem returns.*Did you mean `Fq`"):
        pol(theta=["Fqq"])
    with pytest.raises(SpecError, match="both name x"):
        pol(theta=["Fq", "fr", "x"])
    with pytest.raises(SpecError, match="`fq` is not one of policy.theta"):
        pol(learn=["fq"])
    with pytest.raises(SpecError, match="the plant state has 4"):
        pol(plant=LinPlant(np.eye(4), np.zeros((4, 2))))
    with pytest.raises(SpecError, match="the plant has 1 inputs"):
        pol(plant=LinPlant(np.eye(3), np.zeros((3, 1))))
    with pytest.raises(SpecError, match=r"policy.init.fr: expected shape \(2,\)"):
        pol(init={"fr": [1.0, 2.0, 3.0]})
    with pytest.raises(SpecError, match="not found"):
        make_policy(CvxpyPolicy(structure="cvxpy", problem="nope.py:f", theta=[], observation=[]), plant3(), base_dir=ASSETS)
    with pytest.raises(SpecError, match="features are not supported"):
        pol(features=["x0"])
    with pytest.raises(SpecError, match="expected a cvxpy.Problem"):
        compile_qp("problem", [])
    with pytest.raises(SpecError, match="listed twice"):
        import importlib.util

        s = importlib.util.spec_from_file_location("qp_problems_t2", ASSETS / "qp_problems.py")
        mod = importlib.util.module_from_spec(s)
        s.loader.exec_module(mod)
        prob, named, _ = mod.unlisted()
        compile_qp(prob, [named["x"], named["w"], named["x"]])


def test_init_values_and_learn_subset():
    p = pol(init={"fr": [1.0, 2.0]}, learn=["fr"])
    assert set(p.learnable()) == {"fr"} and torch.equal(p.theta["fr"].detach(), torch.tensor([1.0, 2.0], dtype=torch.float64))
