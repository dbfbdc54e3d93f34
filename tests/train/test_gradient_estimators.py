"""Black-box gradient estimators (e2eqp_cli/gradients.py) against the analytic gradient of the same
rollout loss on differentiable plants, determinism, the population evaluation against the
analytic path, return shaping against scipy, and the spec refusals."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import scipy.stats
import torch

from e2eqp_cli.assemble import build_experiment
from e2eqp_cli.config import load_spec
from e2eqp_cli.errors import SpecError
from e2eqp_cli.gradients import (
    estimate_gradient,
    flat,
    policy_parameters,
    population_losses,
    shape_losses,
)
from e2eqp_cli.sampling import sample_batch
from e2eqp_cli.train import batch_loss

ROOT = Path(__file__).resolve().parents[2]
DI_MPC = ROOT / "tests" / "assets" / "di_mpc.yaml"

PENDULUM_PROJECTION = """
name: pendulum_projection
seed: 0
plant: {kind: pendulum}
initial_state:
  operating_point: upright
  states: {theta: {uniform: [-1.0, 1.0]}, theta_dot: {uniform: [-1.0, 1.0]}}
policy:
  structure: projection
  hidden: 4
  features: [cos(theta), sin(theta), theta_dot]
  init_scale: 0.5
  output_scale: 2.0
objective:
  horizon: 20
  loss: {kind: quadratic, Q: [1.0, 0.1], R: 0.001, wrap: [theta]}
  over_plants: mean
  over_disturbances: {kind: cvar, alpha: 0.5}
train: {rollouts: 8}
"""


def cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(a @ b / (a.norm() * b.norm()))


def _setup(ls, B: int, T: int, seed: int = 3):
    exp = build_experiment(ls)
    batch = sample_batch(ls.spec, exp.plant, n_plants=1, n_rollouts=B, T=T, gen=torch.Generator().manual_seed(seed))
    return exp, batch


def _analytic(exp, batch, T: int) -> torch.Tensor:
    params = policy_parameters(exp)
    L, *_ = batch_loss(exp, batch, T)
    return torch.cat([g.reshape(-1) for g in torch.autograd.grad(L, list(params.values()))])


def _estimate(exp, batch, T: int, cfg: dict, seed: int = 0) -> torch.Tensor:
    from pydantic import TypeAdapter

    from e2eqp_cli.blackbox_spec import Gradient

    est = estimate_gradient(exp, batch, T, torch.Generator().manual_seed(seed), TypeAdapter(Gradient).validate_python(cfg))
    return torch.cat([g.reshape(-1) for g in est.grads.values()])


@pytest.mark.parametrize("kind", ["es", "spsa"])
def test_estimate_agrees_with_analytic_gradient_mpc(kind):
    """MPC with learned Q, R, P (d = 5) on the double integrator, input bounds active in part of
    the batch: n = 8(d + 1) = 48 pairs (predicted cos ≈ 0.94; ≈ 4.3(d + 1) pairs give 0.9 on
    average, 8(d + 1) gave ≥ 0.9 on every seed measured: bench/blackbox.md)."""
    ls = load_spec(DI_MPC, ["objective.horizon=15", "policy.cost={Q: [1.0, 1.0], R: 0.1, P: [1.0, 1.0]}"])
    exp, batch = _setup(ls, B=8, T=15)
    d = flat(policy_parameters(exp)).numel()
    assert d == 5
    traj_u = batch_loss(exp, batch, 15)[2].u.detach()
    assert bool((traj_u.abs() > 1 - 1e-6).any()) and bool((traj_u.abs() < 0.99).any())  # both branches
    g = _analytic(exp, batch, 15)
    cfg = {"kind": "es", "pairs": 48, "sigma": 1e-4, "shaping": "none"} if kind == "es" else {"kind": "spsa", "pairs": 48, "c": 1e-4}
    cos = cosine(_estimate(exp, batch, 15, cfg), g)
    assert cos >= 0.9, cos


def test_es_agrees_with_analytic_gradient_projection_pendulum():
    """Projection QP (d = 21) on the pendulum with a CVaR over rollouts: n = 8(d + 1) = 176 pairs
    (predicted cos ≈ 0.94)."""
    ls = load_spec(text=PENDULUM_PROJECTION)
    exp, batch = _setup(ls, B=8, T=20)
    d = flat(policy_parameters(exp)).numel()
    assert d == 21
    g = _analytic(exp, batch, 20)
    ghat = _estimate(exp, batch, 20, {"kind": "es", "pairs": 8 * (d + 1), "sigma": 1e-4, "shaping": "none"})
    cos = cosine(ghat, g)
    assert cos >= 0.9, cos
    # unshaped ES estimates the gradient itself, not only its direction
    assert 0.7 < float(ghat.norm() / g.norm()) < 1.5
    # too few pairs for d = 21: the direction is far off (prediction (1 + 22/2)^(-1/2) ≈ 0.29)
    few = cosine(_estimate(exp, batch, 20, {"kind": "es", "pairs": 2, "sigma": 1e-4, "shaping": "none"}), g)
    assert few < 0.8, few


def test_estimate_is_deterministic_with_a_seed():
    ls = load_spec(text=PENDULUM_PROJECTION)
    exp, batch = _setup(ls, B=4, T=10)
    cfg = {"kind": "es", "pairs": 6, "sigma": 0.05, "shaping": "rank"}
    a, b = _estimate(exp, batch, 10, cfg, seed=7), _estimate(exp, batch, 10, cfg, seed=7)
    assert torch.equal(a, b)
    assert not torch.equal(a, _estimate(exp, batch, 10, cfg, seed=8))
    theta0 = flat(policy_parameters(exp))
    _estimate(exp, batch, 10, cfg)
    assert torch.equal(flat(policy_parameters(exp)), theta0)  # θ restored after the population


def test_population_loss_equals_the_analytic_loss_under_cvar():
    """K copies of θ in one population rollout: each L_k equals the analytic path's L (CVaR over
    rollouts), and a perturbed θ equals the analytic loss evaluated at that θ."""
    ls = load_spec(text=PENDULUM_PROJECTION)
    exp, batch = _setup(ls, B=8, T=20)
    params = policy_parameters(exp)
    theta = flat(params)
    L0, J0, _, _ = batch_loss(exp, batch, 20)
    delta = 0.1 * torch.randn(theta.numel(), generator=torch.Generator().manual_seed(1))
    res = population_losses(exp, torch.stack([theta, theta + delta, theta]), batch, 20)
    assert torch.allclose(res.L[0], L0.detach(), rtol=1e-12, atol=1e-14)
    assert torch.allclose(res.L[2], L0.detach(), rtol=1e-12, atol=1e-14)
    assert torch.allclose(res.J[0], J0.detach(), rtol=1e-12, atol=1e-14)
    # the CVaR of the rollout losses, computed here directly: mean of the worst half
    assert math.isclose(float(res.L[0]), float(torch.sort(J0.detach(), descending=True).values[:4].mean()), rel_tol=1e-12)
    with torch.no_grad():
        i = 0
        for p in params.values():
            p.add_(delta[i:i + p.numel()].reshape(p.shape))
            i += p.numel()
        L1, *_ = batch_loss(exp, batch, 20)
    assert torch.allclose(res.L[1], L1, rtol=1e-12, atol=1e-14)


def test_population_of_mpc_matches_per_theta_rollouts():
    """MPC's H depends on θ: the stacked solve must give each member its own QP."""
    ls = load_spec(DI_MPC, ["objective.horizon=10"])
    exp, batch = _setup(ls, B=4, T=10)
    params = policy_parameters(exp)
    theta = flat(params)
    delta = torch.randn(theta.numel(), generator=torch.Generator().manual_seed(0))  # not a common scale:
    thetas = torch.stack([theta, theta + delta, theta - delta])  # MPC is invariant to scaling Q, R, P together
    res = population_losses(exp, thetas, batch, 10)
    for k in range(3):
        with torch.no_grad():
            i = 0
            for p in params.values():
                p.copy_(thetas[k, i:i + p.numel()].reshape(p.shape))
                i += p.numel()
            Lk, *_ = batch_loss(exp, batch, 10)
        assert torch.allclose(res.L[k], Lk, rtol=1e-9), k
    assert len({round(float(v), 9) for v in res.L}) == 3


def test_rank_shaping_matches_scipy_rankdata():
    L = torch.tensor([3.0, -1.0, 2.0, 2.0, 10.0, 0.5])
    ref = (scipy.stats.rankdata(L.numpy()) - 1) / (L.numel() - 1) - 0.5
    assert np.allclose(shape_losses(L, "rank").numpy(), ref)
    assert np.allclose(shape_losses(L, "normalize").numpy(), (L / L.std()).numpy())
    assert torch.equal(shape_losses(L, "none"), L)


def _di_observer(learn_policy: bool):
    """The double-integrator MPC with a learned Luenberger observer under measurement noise and
    process noise (θ = L_x (2×2), L_c (1×2), and Q, R, P when the policy learns too)."""
    over = ["objective.horizon=15", "policy.cost={Q: [1.0, 1.0], R: 0.1, P: [1.0, 1.0]}",
            "estimator={kind: luenberger, L_x: 0.5, L_c: 1.0, measurement_noise: 0.05}",
            "disturbance={kind: gaussian, std: 0.2}"]
    return load_spec(DI_MPC, over + ([] if learn_policy else ["policy.learn=[]"]))


def test_es_perturbs_learned_estimator_gains():
    """θ = the observer's gains only (d = 6): the ES estimate of ∇L agrees with backpropagation
    through the closed loop (observer included) at n = 8(d + 1) = 56 pairs."""
    exp, batch = _setup(_di_observer(False), B=8, T=15)
    params = policy_parameters(exp)
    assert list(params) == ["estimator.L_x", "estimator.L_c"]
    g = _analytic(exp, batch, 15)
    cos = cosine(_estimate(exp, batch, 15, {"kind": "es", "pairs": 56, "sigma": 1e-4, "shaping": "none"}), g)
    assert cos >= 0.9, cos


def test_population_with_observer_gains_matches_per_theta_rollouts():
    """Each θ_k (policy costs and observer gains) in the population scores what it scores alone."""
    exp, batch = _setup(_di_observer(True), B=4, T=10)
    params = policy_parameters(exp)
    theta = flat(params)
    gen = torch.Generator().manual_seed(5)
    thetas = theta + 0.2 * torch.randn(3, theta.numel(), generator=gen, dtype=theta.dtype)
    pop = population_losses(exp, thetas, batch, 10)
    from e2eqp_cli.gradients import unflat

    for k in range(3):
        with torch.no_grad():
            for p, v in zip(params.values(), unflat(thetas[k], params).values()):
                p.copy_(v)
            L, J, _, _ = batch_loss(exp, batch, 10)
        assert torch.allclose(pop.L[k], L, rtol=1e-10, atol=1e-12), (k, pop.L[k], L)
        assert torch.allclose(pop.J[k], J, rtol=1e-10, atol=1e-12)


def test_validate_refuses_analytic_gradients_through_a_black_box():
    text = (ROOT / "specs" / "gym_pendulum.yaml").read_text()
    with pytest.raises(SpecError, match=r"train\.gradient\.kind.*black box.*choose a gradient estimator.*allowed: analytic \(differentiable plants\), es, spsa"):
        load_spec(text=text, overrides=["train.gradient={kind: analytic}"])
    with pytest.raises(SpecError, match=r"unknown gradient kind `ess`; allowed: analytic, es, spsa\. Did you mean `es`\?"):
        load_spec(text=text, overrides=["train.gradient.kind=ess"])
    with pytest.raises(SpecError, match=r"objective\.loss\.kind.*`return` forms the loss from the rewards.*`pendulum` reports none"):
        load_spec(text=PENDULUM_PROJECTION, overrides=["objective.loss={kind: return}"])
