"""Ground contact of the lander: the touchdown event against closed forms, the rest state, no
state below the pad, the event's gradient against finite differences, the metrics, total mass."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from e2eqp_cli.errors import SpecError
from e2eqp_cli.plants import make_plant
from e2eqp_cli.plants.touchdown import TouchdownLoss, landing_metrics, touchdown_events
from e2eqp_cli.rollout import Trajectory

F64 = torch.float64
SPECS = Path(__file__).resolve().parents[2] / "specs"


def _fly(plant, x0, u, T, w=None, p=None):
    """Open-loop trajectory: x0 (B, 8), u (T, B, 2) or (B, 2) held."""
    B = x0.shape[0]
    u = u.expand(T, B, 2) if u.ndim == 2 else u
    w = torch.zeros(T, B, 2, dtype=F64) if w is None else w
    xs = [x0]
    for t in range(T):
        xs.append(plant.step(xs[-1], u[t], w[t], p))
    z = torch.zeros(T, B, dtype=torch.int32)
    x = torch.stack(xs)
    return Trajectory(x=x, u=u, w=w, y=x[..., [0, 1, 2, 4, 5, 6]], qp_iters=z, qp_status=z,
                      failed=torch.zeros(B, dtype=torch.bool), p=p)


def test_contact_height_is_the_lower_footpad():
    plant = make_plant("lander", {"leg_height": 2.0, "leg_span": 1.5})
    phi = torch.tensor([-0.4, -0.1, 0.0, 0.2, 0.7], dtype=F64)
    x = torch.zeros(5, 8, dtype=F64)
    x[:, 1], x[:, 2] = 10.0, phi
    # feet at CoM − h b ± s n, b = (sin φ, cos φ) the body axis, n = (cos φ, −sin φ) across it
    feet_z = torch.stack([10.0 - 2.0 * phi.cos() + sgn * 1.5 * (-phi.sin()) for sgn in (1.0, -1.0)], 1)
    torch.testing.assert_close(plant.contact_height(x), feet_z.min(1).values, rtol=0, atol=1e-14)


def test_free_fall_touchdown_matches_the_closed_form():
    """Constant thrust, upright or tilted with the slosh at rest along the fall (F = 0: the whole
    vehicle falls at g, nothing turns): z(t) = z0 + v0 t + a t²/2 meets the foot height exactly."""
    plant = make_plant("lander", {})
    L, S, g, m = 2.0, 1.5, 1.62, 2000.0
    cases = [  # z0, zdot0, phi, thrust, ydot
        (5.0, -1.0, 0.0, 2000.0, 0.0),
        (12.3, -0.2, 0.0, 1000.0, 0.4),
        (8.0, 0.5, 0.25, 0.0, -0.7),  # tilted, climbing first, unpowered
        (3.05, -2.5, -0.1, 0.0, 0.0),
    ]
    B = len(cases)
    x0 = torch.zeros(B, 8, dtype=F64)
    u = torch.zeros(B, 2, dtype=F64)
    for i, (z0, v0, phi, F, yd) in enumerate(cases):
        x0[i, 1], x0[i, 5], x0[i, 2], x0[i, 3], x0[i, 4] = z0, v0, phi, phi, yd
        u[i, 0] = F
    # pendulum along the body at φ ≠ 0 only stays put in free fall (F = 0): checked by the tilted cases
    tr = _fly(plant, x0, u, 60)
    td = touchdown_events(plant, tr)
    assert bool(td.landed.all())
    for i, (z0, v0, phi, F, yd) in enumerate(cases):
        a = (F * math.cos(phi)) / m - g
        zc = L * math.cos(phi) + S * abs(math.sin(phi))
        t = (-v0 - math.sqrt(v0**2 - 2 * a * (z0 - zc))) / a
        assert float(td.time[i]) == pytest.approx(t, abs=1e-11)
        s = td.state[i]
        assert float(s[5]) == pytest.approx(v0 + a * t, abs=1e-10)
        assert float(s[1]) == pytest.approx(zc, abs=1e-11)
        assert float(s[0]) == pytest.approx(yd * t + 0.5 * (F * math.sin(phi) / m) * t**2, abs=1e-10)
        k = int(td.index[i])
        assert k == math.ceil(t / plant.dt - 1e-12)
        # at rest after touchdown: pose frozen, velocities zero
        rest = tr.x[k + 1:, i]
        torch.testing.assert_close(rest[:, :4], s[:4].expand_as(rest[:, :4]), rtol=0, atol=0)
        assert bool((rest[:, 4:] == 0).all())
    assert float(plant.contact_height(tr.x).min()) >= 0.0


def test_no_sample_below_the_pad_and_no_touchdown_without_ground():
    g = torch.Generator().manual_seed(0)
    plant = make_plant("lander", {})
    B = 64
    x0 = torch.zeros(B, 8, dtype=F64)
    x0[:, 1] = 2.5 + 4 * torch.rand(B, generator=g, dtype=F64)
    x0[:, 2:4] = 0.3 * torch.randn(B, 2, generator=g, dtype=F64)
    x0[:, 4:] = torch.randn(B, 4, generator=g, dtype=F64)
    u = torch.stack((800 + 7200 * torch.rand(40, B, generator=g, dtype=F64),
                     0.17 * (2 * torch.rand(40, B, generator=g, dtype=F64) - 1)), -1)
    tr = _fly(plant, x0, u, 40, p={"slosh_mass": 500 + 1000 * torch.rand(B, generator=g, dtype=F64)})
    assert float(plant.contact_height(tr.x).min()) >= 0.0
    td = touchdown_events(plant, tr)
    assert 0 < int(td.landed.sum()) < B  # both kinds in the fixture
    free = make_plant("lander", {"ground_contact": False})
    tr2 = _fly(free, x0, u, 40, p=tr.p)
    assert float(free.contact_height(tr2.x).min()) < -1.0  # without the ground they would go through
    with pytest.raises(SpecError, match="needs a plant with ground contact"):
        touchdown_events(free, tr2)


def test_event_gradient_matches_finite_differences():
    """d(touchdown state, time)/d(x0) through the plant's in-step interpolation (bisection + one
    Newton step): torch.autograd.gradcheck against central differences, tilt and slosh in motion."""
    plant = make_plant("lander", {"slosh_length": 0.4})
    x0 = torch.tensor([[1.0, 3.4, 0.15, -0.1, 0.8, -1.5, -0.2, 0.5],
                       [-2.0, 3.9, -0.05, 0.2, -0.3, -2.2, 0.1, -0.3]], dtype=F64)
    u = torch.tensor([[2500.0, 0.05], [3000.0, -0.08]], dtype=F64)
    base = touchdown_events(plant, _fly(plant, x0, u, 12))
    assert bool(base.landed.all()) and bool((base.index > 3).all())

    def f(x):
        tr = _fly(plant, x, u, 12)
        td = touchdown_events(plant, tr, with_time=False)
        assert torch.equal(td.index, base.index)  # the perturbation stays within the touchdown step
        return td.state

    assert torch.autograd.gradcheck(f, (x0.clone().requires_grad_(),), eps=1e-6, atol=1e-6, rtol=1e-5)


def test_touchdown_loss_gradient_in_closed_loop_matches_finite_differences():
    """The masked loss through an MPC closed loop: gradient w.r.t. the learned Q weights against
    central differences, on a batch with vehicles that land and one that does not."""
    from e2eqp_cli.assemble import build_experiment
    from e2eqp_cli.config import load_spec
    from e2eqp_cli.rollout import rollout
    from e2eqp_cli.sampling import sample_batch

    ls = load_spec(SPECS / "lander_nominal.yaml", ["objective.horizon=30", "policy.horizon=4",
                                                  "initial_state.states.z={uniform: [2.6, 5.0]}"])
    exp = build_experiment(ls)
    batch = sample_batch(ls.spec, exp.plant, n_plants=6, n_rollouts=1, T=30, gen=torch.Generator().manual_seed(1))
    batch.x0[0, 1], batch.x0[0, 5] = 30.0, 0.0  # this one cannot land within 3 s
    theta = exp.policy.Qw.log_diag

    def J_of():
        tr = rollout(exp.plant, exp.policy, exp.estimator, batch, 30)
        return exp.loss(tr).sum(), touchdown_events(exp.plant, tr, with_time=False)

    J, td = J_of()
    assert bool(td.landed[1:].all()) and not bool(td.landed[0])
    (grad,) = torch.autograd.grad(J, theta)
    fd = torch.zeros_like(theta)
    h = 1e-5
    with torch.no_grad():
        for i in range(theta.numel()):
            theta.view(-1)[i] += h
            jp, tdp = J_of()
            theta.view(-1)[i] -= 2 * h
            jm, tdm = J_of()
            theta.view(-1)[i] += h
            assert torch.equal(tdp.index, td.index) and torch.equal(tdm.index, td.index)
            fd.view(-1)[i] = (jp - jm) / (2 * h)
    assert float(grad.abs().max()) > 1e-3
    torch.testing.assert_close(grad, fd, rtol=1e-4, atol=1e-6 * float(fd.abs().max()))


def test_loss_terms_on_a_known_touchdown():
    """J of the touchdown loss on the closed-form free fall: the weighted squares of the touchdown
    state, the running cost only while airborne, and w_alt z_c(x_T)² for the vehicle still flying."""
    from e2eqp_cli.plants.touchdown import TouchdownLossSpec as Cfg

    plant = make_plant("lander", {})
    x0 = torch.zeros(2, 8, dtype=F64)
    x0[:, 1], x0[:, 5], x0[:, 4] = torch.tensor([5.0, 40.0], dtype=F64), -1.0, 0.3
    x0[:, 0] = torch.tensor([1.0, -3.0], dtype=F64)
    u = torch.tensor([[2000.0, 0.0], [3240.0, 0.0]], dtype=F64)
    tr = _fly(plant, x0, u, 30)
    cfg = Cfg(kind="touchdown", target=0.5, position=2.0, vertical_speed=3.0, horizontal_speed=5.0, tilt=7.0,
              tilt_rate=11.0, not_landed=13.0, Q=[0, 0, 0, 0, 1.0, 0, 0, 0], R=[1e-6, 0.0])
    J = TouchdownLoss(cfg, plant)(tr)
    td = touchdown_events(plant, tr)
    assert bool(td.landed[0]) and not bool(td.landed[1])
    k = int(td.index[0])
    s = td.state[0]
    run0 = k * 0.3**2 + k * 1e-6 * 2000.0**2
    ref0 = run0 + 2 * (float(s[0]) - 0.5) ** 2 + 3 * float(s[5]) ** 2 + 5 * 0.3**2
    sT = tr.x[-1, 1]
    zc = float(sT[1]) - 2.0
    ref1 = 30 * 0.3**2 + 30 * 1e-6 * 3240.0**2 + 2 * (float(sT[0]) - 0.5) ** 2 + 3 * 1.0 + 5 * 0.3**2 + 13 * zc**2
    assert float(J[0]) == pytest.approx(ref0, rel=1e-12)
    assert float(J[1]) == pytest.approx(ref1, rel=1e-12)


def test_landing_metrics_on_a_known_touchdown():
    from types import SimpleNamespace

    from e2eqp_cli.config import load_spec

    spec = load_spec(SPECS / "lander_nominal.yaml").spec
    plant = make_plant("lander", {})
    x0 = torch.zeros(3, 8, dtype=F64)
    x0[:, 1] = torch.tensor([5.0, 40.0, 3.0], dtype=F64)
    x0[:, 5] = -1.0
    x0[:, 0] = torch.tensor([1.0, -3.0, 0.2], dtype=F64)
    x0[:, 4] = torch.tensor([0.4, 0.0, -0.6], dtype=F64)
    u = torch.tensor([[2000.0, 0.0], [3240.0, 0.0], [0.0, 0.0]], dtype=F64)
    tr = _fly(plant, x0, u, 30)
    per, out = landing_metrics(SimpleNamespace(plant=plant), tr, spec)
    g, m = 1.62, 2000.0
    for i, F in ((0, 2000.0), (2, 0.0)):
        a = F / m - g
        t = (1.0 - math.sqrt(1.0 - 2 * a * (float(x0[i, 1]) - 2.0))) / a
        assert per["touchdown_time"][i] == pytest.approx(t, abs=1e-11)
        assert per["landing_error"][i] == pytest.approx(abs(float(x0[i, 0]) + float(x0[i, 4]) * t), abs=1e-10)
        assert per["touchdown_vertical_speed"][i] == pytest.approx(1.0 - a * t, abs=1e-10)
        assert per["touchdown_speed"][i] == pytest.approx(math.hypot(1.0 - a * t, float(x0[i, 4])), abs=1e-10)
    # vehicle 1 hovers at 40 m descending at 1 m/s: still flying at T = 3 s, counted with its distance at T
    assert per["landed"].tolist() == [1.0, 0.0, 1.0] and out["not_landed"] == [1]
    assert per["landing_error"][1] == pytest.approx(3.0) and math.isnan(per["touchdown_time"][1])
    assert per["contact_height_at_T"][1] == pytest.approx(40.0 - 3.0 - 2.0)
    np.testing.assert_allclose(per["miss_at_T"], per["landing_error"], rtol=0, atol=1e-12)
    assert out["landed_fraction"] == pytest.approx(2 / 3)
    assert out["fraction_within_1m"] == pytest.approx(float(np.mean(per["landing_error"] <= 1.0)))


# ------------------------------------------------------------------ total mass
def test_fixed_total_mass_keeps_hover_thrust_for_any_slosh_mass():
    mf = torch.tensor([500.0, 1000.0, 1500.0], dtype=F64)
    x = torch.zeros(3, 8, dtype=F64)
    x[:, 1] = 30.0
    u = torch.tensor([[2000.0 * 1.62, 0.0]], dtype=F64).expand(3, 2)
    fixed = make_plant("lander", {"fixed_total_mass": True})
    torch.testing.assert_close(fixed.xdot(x, u, p={"slosh_mass": mf}), torch.zeros(3, 8, dtype=F64), rtol=0, atol=1e-12)
    loose = make_plant("lander", {})
    zdd = loose.xdot(x, u, p={"slosh_mass": mf})[:, 5]
    torch.testing.assert_close(zdd, 3240.0 / (1000.0 + mf) - 1.62, rtol=1e-12, atol=1e-12)
    # energy uses the same masses: m1 = 2000 − m_f, so the potential is 2000 g z either way
    torch.testing.assert_close(fixed.energy(x, p={"slosh_mass": mf}), torch.full((3,), 2000 * 1.62 * 30.0, dtype=F64)
                               - 1.62 * mf * 0.8, rtol=1e-12, atol=1e-9)


def test_fixed_total_mass_errors():
    fixed = make_plant("lander", {"fixed_total_mass": True})
    x = torch.zeros(2, 8, dtype=F64)
    x[:, 1] = 30.0
    u = torch.zeros(2, 2, dtype=F64)
    with pytest.raises(SpecError, match="`dry_mass` cannot be randomized with fixed_total_mass"):
        fixed.step(x, u, p={"dry_mass": torch.tensor([900.0, 1100.0], dtype=F64)})
    with pytest.raises(SpecError, match="slosh_mass must stay below 2000 kg"):
        fixed.step(x, u, p={"slosh_mass": torch.tensor([900.0, 2100.0], dtype=F64)})


def test_linearization_is_free_flight():
    a = make_plant("lander", {})
    b = make_plant("lander", {"ground_contact": False})
    x0, u0 = a.operating_point("hover")
    for ja, jb in zip(a.linearize(x0, u0), b.linearize(x0, u0)):
        torch.testing.assert_close(ja, jb, rtol=0, atol=0)
    assert float(a.linearize(x0, u0)[0][1, 5]) == pytest.approx(0.1)  # z moves: the hover point is not "landed"


def test_touchdown_loss_needs_a_ground():
    from e2eqp_cli.assemble import build_experiment
    from e2eqp_cli.config import load_spec

    ls = load_spec(SPECS / "lander_dr.yaml", ["plant.params.ground_contact=false"])
    with pytest.raises(SpecError, match=r"objective.loss.kind \(line \d+\): touchdown: needs a plant with ground contact"):
        build_experiment(ls)
    ls = load_spec(SPECS / "di_h2.yaml", ["objective.loss={kind: touchdown}"])
    with pytest.raises(SpecError, match=r"needs a plant with ground contact .*plant `double_integrator` has none"):
        build_experiment(ls)
