"""projection ≡ mlp (paper §III-A): same actions and gradients with copied weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from policy_helpers import LinPlant, double_integrator, ref_solve

from e2eqp_cli.errors import SpecError
from e2eqp_cli.policies import make_policy
from e2eqp_cli.policies.mlp import MLPSpec as MLPPolicy
from e2eqp_cli.policies.projection import ProjectionSpec as ProjectionPolicy


def cartpole_like():
    A = np.eye(4)
    B = np.ones((4, 1))
    return LinPlant(A, B, state_names=["x", "x_dot", "theta", "theta_dot"])


def pair(hidden=16, **kw):
    plant = cartpole_like()
    proj = make_policy(ProjectionPolicy(structure="projection", hidden=hidden, **kw), plant, base_dir=".")
    mlp = make_policy(MLPPolicy(structure="mlp", hidden=hidden, **kw), plant, base_dir=".")
    mlp.load_state_dict(proj.state_dict())
    return plant, proj, mlp


FEATS = ["x", "x_dot", "sin(theta)", "cos(theta)", "theta_dot"]


def test_same_parameter_layout():
    _, proj, mlp = pair(features=FEATS)
    assert list(proj.state_dict()) == list(mlp.state_dict()) == ["W1", "b1", "W2", "b2"]
    assert proj.W1.shape == (16, 5) and proj.W2.shape == (1, 16)
    assert set(proj.learnable()) == {"W1", "b1", "W2", "b2"}


def test_build_matches_relu_and_reference():
    _, proj, _ = pair(features=FEATS)
    obs = torch.randn(6, 4, dtype=torch.float64)
    d = proj.build(obs)
    assert d.H.shape == (16, 16) and d.G.shape == (16, 16) and d.h.shape == (16,)
    z = ref_solve(d)
    pre = proj.pre_activation(obs).detach()
    assert torch.allclose(z, torch.relu(pre), atol=1e-7)
    # mixed activity within each sample
    assert ((pre > 0).sum(1) > 0).all() and ((pre < 0).sum(1) > 0).all()


def test_cvxpy_form_matches_build():
    _, proj, _ = pair(hidden=8)  # affine features only
    form = proj.to_cvxpy()
    assert form.problem.is_dpp()
    obs = torch.randn(4, 4, dtype=torch.float64)
    zt = ref_solve(proj.build(obs))
    for i in range(4):
        assert np.allclose(form.solve(obs[i].numpy()), zt[i].numpy(), atol=1e-6)


def test_cvxpy_form_rejects_trig_features():
    _, proj, _ = pair(features=FEATS)
    with pytest.raises(SpecError, match="sin/cos features are not affine"):
        proj.to_cvxpy()


def test_projection_equals_mlp_actions_and_gradients():
    _, proj, mlp = pair(features=FEATS)
    obs = 2 * torch.randn(64, 4, dtype=torch.float64)
    up, info = proj(obs)
    um, none = mlp(obs)
    assert none is None and (info.status == 0).all()
    assert torch.allclose(up, um, atol=1e-9, rtol=0)
    pre = proj.pre_activation(obs)
    assert ((pre > 0).any(1) & (pre < 0).any(1)).all()  # different hidden units active per state
    gp = torch.autograd.grad(up.square().sum(), [proj.W1, proj.b1, proj.W2, proj.b2])
    gm = torch.autograd.grad(um.square().sum(), [mlp.W1, mlp.b1, mlp.W2, mlp.b2])
    for a, b in zip(gp, gm, strict=False):
        assert torch.allclose(a, b, atol=1e-8, rtol=1e-8)


def test_projection_gradcheck():
    _, proj, _ = pair(hidden=5)
    obs = torch.randn(3, 4, dtype=torch.float64)
    pre = proj.pre_activation(obs).detach()
    assert (pre.abs() > 1e-3).all() and (pre > 0).any() and (pre < 0).any()
    names = ["W1", "b1", "W2", "b2"]
    p0 = [getattr(proj, n).detach().clone() for n in names]

    from torch.func import functional_call

    def f(*ps):
        return functional_call(proj, dict(zip(names, ps, strict=False)), (obs,))[0]

    assert torch.autograd.gradcheck(f, [p.requires_grad_() for p in p0], atol=1e-6)


def test_learn_subset_and_bounds():
    plant = double_integrator(bounds=([-1.0], [1.0]))
    pol = make_policy(
        ProjectionPolicy(structure="projection", hidden=4, learn=["W2"], input_bounds={"from_plant": True}),
        plant, base_dir=".",
    )
    assert set(pol.learnable()) == {"W2"} and not pol.W1.requires_grad
    with torch.no_grad():
        pol.b2.fill_(5.0)
    u = pol.readout(torch.zeros(2, 4, dtype=torch.float64))
    assert torch.equal(u, torch.ones(2, 1, dtype=torch.float64))


def test_errors():
    plant = cartpole_like()
    with pytest.raises(SpecError, match=r"unknown feature `sin\(thta\)`.*Did you mean `theta`"):
        make_policy(ProjectionPolicy(structure="projection", features=["sin(thta)"]), plant, base_dir=".")
    with pytest.raises(SpecError, match="`W3` is not a parameter of the projection policy.*allowed: W1, b1, W2, b2"):
        make_policy(ProjectionPolicy(structure="projection", learn=["W3"]), plant, base_dir=".")
    with pytest.raises(SpecError, match="takes the state"):
        make_policy(MLPPolicy(structure="mlp"), plant, obs_kind="history", base_dir=".")
    with pytest.raises(SpecError, match="has no input bounds"):
        make_policy(ProjectionPolicy(structure="projection", input_bounds={"from_plant": True}), plant, base_dir=".")
    with pytest.raises(SpecError, match="expected 1 values"):
        make_policy(ProjectionPolicy(structure="projection", input_bounds={"lo": [0, 1]}), plant, base_dir=".")
    with pytest.raises(SpecError, match="obs_kind must be one of"):
        make_policy(MLPPolicy(structure="mlp"), plant, obs_kind="states", base_dir=".")


def test_unknown_structure():
    from e2eqp_cli.policies import get_structure

    with pytest.raises(SpecError, match="unknown policy structure `mcp`.*Did you mean `mpc`"):
        get_structure("mcp")


def test_obs_shape_error():
    from e2eqp_cli.errors import ShapeError

    _, _, mlp = pair()
    with pytest.raises(ShapeError, match=r"obs: expected shape \(M, 4\) for the mlp policy, got \(3, 5\)"):
        mlp(torch.zeros(3, 5, dtype=torch.float64))
