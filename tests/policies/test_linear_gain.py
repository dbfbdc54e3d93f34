from __future__ import annotations

import control
import numpy as np
import pytest
import torch
from policy_helpers import double_integrator, ref_solve
from torch.func import functional_call

from e2eqp_cli.errors import SpecError
from e2eqp_cli.objective import GainRatioLossSpec as GainRatioLoss
from e2eqp_cli.objective import QuadraticLossSpec as QuadraticLoss
from e2eqp_cli.plants import make_plant
from e2eqp_cli.policies import make_policy
from e2eqp_cli.policies.linear_gain import LinearGainSpec as LinearGainPolicy


def lg(plant, **kw):
    extra = {k: kw.pop(k) for k in ("loss", "obs_kind", "family") if k in kw}
    return make_policy(LinearGainPolicy(structure="linear_gain", **kw), plant, base_dir=".", **extra)


def test_lqr_gain_from_loss_weights():
    plant = make_plant("double_integrator")
    pol = lg(plant, K="lqr", loss=QuadraticLoss(Q=[1.0, 0.5], R=0.1))
    A, B, _ = plant.linearize(torch.zeros(2), torch.zeros(1))
    K, _, _ = control.dlqr(A.numpy(), B.numpy(), np.diag([1.0, 0.5]), 0.1)
    assert np.allclose(pol.K.detach().numpy(), K, atol=1e-9)
    assert pol.learnable() == {}  # a baseline gain is fixed by default
    x = torch.randn(5, 2, dtype=torch.float64)
    u, info = pol(x)
    assert info is None and torch.allclose(u, -x @ pol.K.T)


def test_qp_form_and_cvxpy_agree_and_gradcheck():
    plant = double_integrator()
    pol = lg(plant, K=[[1.0, 2.0]])
    assert set(pol.learnable()) == {"K"}
    x = torch.randn(4, 2, dtype=torch.float64)
    u = pol(x)[0]
    assert torch.allclose(ref_solve(pol.build(x)), u, atol=1e-7)
    form = pol.to_cvxpy()
    assert form.problem.is_dpp()
    for i in range(4):
        assert np.allclose(form.solve(x[i].numpy()), u[i].detach().numpy(), atol=1e-6)
    K = pol.K.detach().clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda K: functional_call(pol, {"K": K}, (x,))[0], [K])


def test_hinf_gain():
    plant = make_plant("double_integrator")
    if plant.nw == 0:
        pytest.skip("double_integrator has no disturbance input")
    pol = lg(plant, K="hinf", loss=GainRatioLoss(kind="gain_ratio"))
    from e2eqp_cli.baselines import hinf_state_feedback

    A, B, Bw = (t.numpy() for t in plant.linearize(torch.zeros(2), torch.zeros(1)))
    K, _ = hinf_state_feedback(A, B, Bw, np.eye(2), np.eye(1))
    assert np.allclose(pol.K.detach().numpy(), K)


def test_errors():
    plant = double_integrator()
    with pytest.raises(SpecError, match=r"policy.K: expected a 1×2 matrix"):
        lg(plant, K=[[1.0, 2.0, 3.0]])
    with pytest.raises(SpecError, match="lqr needs a positive-definite input weight R"):
        lg(plant, K="lqr", loss=QuadraticLoss(Q=1.0, R=0.0))
    with pytest.raises(SpecError, match="hinf needs a plant with disturbance inputs"):
        lg(plant, K="hinf")
    with pytest.raises(SpecError, match="lmi needs the plant family"):
        lg(plant, K="lmi")
    with pytest.raises(SpecError, match="not `history`"):
        lg(plant, K=[[1.0, 1.0]], obs_kind="history")
    with pytest.raises(SpecError, match="features are not supported"):
        lg(plant, K=[[1.0, 1.0]], features=["pos"])


def test_saturated_gain_is_the_box_qp_and_reports_itself():
    """input_bounds: u = clip(−Kx) equals the box QP solved by Clarabel (cvxpy form) and by our
    solver on build()'s data; the gradient is the QP's (0 on saturated members)."""
    from e2eqp_cli.config.schema import BoundsSpec
    from e2eqp_cli.qp import solve_qp

    plant = make_plant("mass_spring_damper", {"force_max": 2.0})  # actuator limits ±2 N
    pol = lg(plant, K=[[3.0, 1.0]], input_bounds=BoundsSpec(from_plant=True))
    lo, hi = plant.input_bounds()
    assert pol.saturated and torch.equal(pol.u_hi, hi)
    x = torch.tensor([[0.1, 0.0], [5.0, 2.0], [-4.0, -1.0]], dtype=torch.float64) * float(hi[0])
    u, _ = pol(x)
    assert torch.all(u <= hi) and torch.all(u >= lo) and u[1, 0] == lo[0] and u[2, 0] == hi[0]
    form = pol.to_cvxpy()
    for i in range(3):
        assert np.allclose(form.solve(x[i].numpy()), u[i].detach().numpy(), atol=1e-7)
    d = pol.build(x)
    z = solve_qp(*d.as_args())
    assert torch.allclose(z, u, atol=1e-7)
    assert "saturated: u = clip(" in pol.describe()
    K = pol.K.detach().clone().requires_grad_(True)
    uu = torch.clamp(-(x @ K.T), lo, hi)
    g, = torch.autograd.grad(uu.sum(), K)
    assert torch.allclose(g, -x[:1])  # only the unsaturated member contributes


def test_unbounded_gain_has_no_constraints():
    plant = make_plant("double_integrator")
    pol = lg(plant, K=[[1.0, 2.0]])
    assert not pol.saturated and pol.build(torch.zeros(2, 2)).G is None
