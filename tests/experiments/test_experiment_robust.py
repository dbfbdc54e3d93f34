"""The robust-control experiment (§III-B): gain extraction, sampled vs true objectives, family
worst cases and exact costs, each against an independent reference."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from e2eqp_cli.assemble import build_experiment
from e2eqp_cli.baselines import (
    closed_loop,
    dlqr,
    double_integrator,
    family_grid,
    finite_horizon_gain,
    freq_gain,
    h2_norm,
    hinf_norm,
    worst_case_hinf,
)
from e2eqp_cli.config import load_spec
from e2eqp_cli.errors import SpecError
from e2eqp_cli.experiments import robust as R

SPECS = Path(__file__).resolve().parents[2] / "specs"
EYE2, EYE1 = np.eye(2), np.eye(1)


def _exp(spec: str, overrides: list[str]):
    ls = load_spec(SPECS / spec, overrides)
    return ls, build_experiment(ls)


def _bank(M: int, discard: int, rho_w: str = "trapezoid_mean") -> list[str]:
    """A bank of M frequencies with a window of 2(M−1) whole periods after `discard` steps."""
    return [
        f"disturbance.n_frequencies={M}",
        f"objective.horizon={discard + 2 * (M - 1)}",
        f"objective.loss.discard={discard}",
        f"objective.over_disturbances={rho_w}",
    ]


@pytest.mark.parametrize("N", [1, 4, 10])
def test_policy_gain_equals_riccati_gain(N):
    """K_θ read off the QP policy at the unit vectors equals the N-step Riccati gain for its Q, R, P."""
    Q, R_, P = [[2.0, 0.0], [0.0, 0.5]], 0.3, [[3.0, 1.0], [1.0, 2.0]]
    ls, exp = _exp(
        "di_h2.yaml",
        [
            f"policy.horizon={N}",
            f"policy.cost.Q={Q}",
            f"policy.cost.R={R_}",
            f"policy.cost.P={P}",
            "policy.cost.parametrization=cholesky",
        ],
    )
    K = R.policy_gain(exp.policy, 2)
    A, B, _ = double_integrator()
    K_ref = finite_horizon_gain(A, B, np.array(Q), np.array([[R_]]), np.array(P), N)
    np.testing.assert_allclose(K, K_ref, rtol=1e-9, atol=1e-12)
    # and the policy is exactly linear: u(x) = −K x at a random state
    x = torch.tensor([[0.3, -1.7]], dtype=torch.float64)
    with torch.no_grad():
        u, _ = exp.policy(x)
    np.testing.assert_allclose(u.numpy(), -x.numpy() @ K.T, rtol=1e-9, atol=1e-12)


def test_bank_gains_are_the_steady_state_frequency_response():
    """With whole periods in the window, each G_j is |T(e^{iω_j})|² of the true closed loop."""
    M, D = 17, 250  # the initial policy's slowest pole is |z| ≈ 0.954: 0.954^250 ≈ 1e-5
    ls, exp = _exp("di_h2.yaml", _bank(M, D))
    K = R.policy_gain(exp.policy, 2)
    _, J = R.sampled_objective(exp, ls.spec)
    A, B, Bw = double_integrator()
    om = np.linspace(0, math.pi, M)
    g2 = freq_gain(*closed_loop(A, B, Bw, K, EYE2, EYE1), om) ** 2
    np.testing.assert_allclose(J[0], g2, rtol=2e-4)


def test_sampled_objectives_converge_to_true_squared_norms():
    """Trapezoid mean -> ‖T‖₂², max over the bank -> ‖T‖∞², the errors shrinking as the bank
    (and with it the window 2(M−1)) grows. The policy is the LQR gain (P = dare, so K_θ = K_H2),
    whose H∞ peak is at ω ≈ 0.06; the trapezoid error decays like ρ^{2(M−1)}, ρ ≈ 0.92 its
    spectral radius, so a coarse bank is far off."""
    A, B, Bw = double_integrator()
    err2, errinf = [], []
    for M in (9, 33, 65):
        ls, exp = _exp("di_h2.yaml", _bank(M, 120) + ["policy.cost.P=dare"])
        K = R.policy_gain(exp.policy, 2)
        cl = closed_loop(A, B, Bw, K, EYE2, EYE1)
        L2, J = R.sampled_objective(exp, ls.spec)
        err2.append(abs(L2 / h2_norm(*cl) ** 2 - 1))
        errinf.append(abs(J.max() / hinf_norm(*cl) ** 2 - 1))
    assert err2[0] > err2[1] > err2[2] and err2[2] < 1e-4 and err2[0] > 1e-2
    # the H∞ error is the grid step π/(M−1) around the peak
    assert errinf[0] > errinf[1] > errinf[2] and errinf[2] < 1.5e-2


def test_family_worst_case_matches_baseline():
    """The vectorized family sweep + exact refinement equals baselines.worst_case_hinf."""
    K = np.array([[3.3745, 9.9229]])
    plants, params = family_grid((0.7, 1.3), (0.0, 0.5), 4, 4, return_params=True)
    _, _, Bw = double_integrator()
    ref, i = worst_case_hinf(K, plants, Bw, EYE2, EYE1)
    got = R.family_worst_hinf(K, (0.7, 1.3), (0.0, 0.5), 0.1, EYE2, EYE1, n=4)
    assert got["value"] == pytest.approx(ref, rel=1e-9)
    assert (got["b"], got["c"]) == pytest.approx(tuple(params[i]))
    # an unstable member makes the worst case infinite
    assert (
        R.family_worst_hinf(np.array([[-1.0, 1.0]]), (0.7, 1.3), (0.0, 0.5), 0.1, EYE2, EYE1, n=3)[
            "value"
        ]
        == math.inf
    )


def test_quadratic_costs_against_simulation_and_pipeline():
    """tr(P_K S0) equals a long simulated sum, and the pipeline's sampled per-plant cost equals
    tr(P_K Ŝ0) with the batch's own empirical second moment Ŝ0."""
    K = np.array([[0.9, 1.6]])
    A, B, _ = double_integrator(0.8, 0.3)
    x0 = np.array([0.7, -0.4])
    x, J = x0.copy(), 0.0
    for _ in range(3000):
        u = -K @ x
        J += x @ x + u @ u
        x = A @ x + B @ u
    got = R.quadratic_costs(K, np.array([[0.8, 0.3]]), 0.1, EYE2, EYE1, np.outer(x0, x0))
    assert got[0] == pytest.approx(J, rel=1e-10)

    ls, exp = _exp(
        "di_entropic.yaml", ["objective.horizon=300", "train.rollouts=8", "train.plants=2"]
    )
    Kp = R.policy_gain(exp.policy, 2)
    _, Jp = R.sampled_objective(exp, ls.spec)
    from e2eqp_cli.sampling import sample_batch

    b = sample_batch(
        ls.spec,
        exp.plant,
        n_plants=2,
        n_rollouts=8,
        T=1,
        gen=torch.Generator().manual_seed(ls.spec.seed),
    )
    x0s = b.x0.numpy().reshape(4, 8, 2)
    params = np.stack([b.p["input_gain"].numpy(), b.p["damping"].numpy()], 1).reshape(4, 8, 2)[:, 0]
    for i in range(4):
        S = x0s[i].T @ x0s[i] / 8
        ref = R.quadratic_costs(Kp, params[i : i + 1], 0.1, EYE2, EYE1, S)[0]
        assert Jp[i].mean() == pytest.approx(ref, rel=1e-6)


def test_common_initial_states_are_shared_by_the_plants():
    from e2eqp_cli.sampling import sample_batch

    for common in (True, False):
        ls, exp = _exp("di_entropic.yaml", [f"initial_state.common={str(common).lower()}"])
        b = sample_batch(
            ls.spec, exp.plant, n_plants=3, n_rollouts=5, T=2, gen=torch.Generator().manual_seed(0)
        )
        x0 = b.x0.reshape(9, 5, 2)
        assert bool((x0 == x0[:1]).all()) is common
        assert len(set(b.p["input_gain"].reshape(9, 5)[:, 0].tolist())) == 3  # the 3×3 grid


def test_second_moment_and_errors():
    ls = load_spec(SPECS / "di_entropic.yaml")
    np.testing.assert_allclose(R.second_moment(ls.spec.initial_state), np.eye(2) / 3, rtol=1e-12)
    ls2 = load_spec(
        SPECS / "di_entropic.yaml", ["initial_state.states.position={loguniform: [0.1, 1]}"]
    )
    with pytest.raises(ValueError, match="no closed-form second moment for `loguniform`"):
        R.second_moment(ls2.spec.initial_state)
    ls3 = load_spec(SPECS / "di_h2.yaml", ["plant.kind=mass_spring_damper", "plant.params={}"])
    with pytest.raises(SpecError, match="expected plant kind double_integrator"):
        R.plant_setting(ls3.spec)


def test_specs_see_the_family_and_the_worst_frequencies():
    """The robust spec's training grid holds the vertices (where the worst plants are) and its
    bank has ω = π and a point within half a grid step of the low-frequency peak (ω ≈ 0.06)."""
    ls = load_spec(SPECS / "di_robust_hinf.yaml")
    s = R.plant_setting(ls.spec)
    assert s["b_range"] == (0.7, 1.3) and s["c_range"] == (0.0, 0.5)
    M = ls.spec.disturbance.n_frequencies
    om = np.linspace(0, math.pi, M)
    assert om[-1] == pytest.approx(math.pi) and np.min(np.abs(om - 0.06)) <= 0.5 * math.pi / (M - 1)
    assert (ls.spec.objective.horizon - ls.spec.objective.loss.discard) % (2 * (M - 1)) == 0
    for name in ("di_h2.yaml", "di_hinf.yaml"):
        sp = load_spec(SPECS / name).spec
        Mh = sp.disturbance.n_frequencies
        assert (sp.objective.horizon - sp.objective.loss.discard) % (2 * (Mh - 1)) == 0
    assert ls.spec.plant.sampling == "grid"
    ent = load_spec(SPECS / "di_entropic.yaml").spec
    assert (
        ent.sweep.path == "objective.over_plants.beta"
        and min(ent.sweep.values) <= 0.01
        and max(ent.sweep.values) >= 10
    )


def test_a_few_iterations_move_the_h2_objective_down(tmp_path):
    """Three Adam steps on a small bank lower the H2 objective and move K_θ towards K_H2; the run's
    report.json has the gain, the true norms and a gain history replayed from metrics.jsonl."""
    from e2eqp_cli.train import run_training

    ls = load_spec(
        SPECS / "di_h2.yaml",
        _bank(9, 60) + ["train.iterations=4", "train.lr=0.1", "log.rollouts=0"],
    )
    res = run_training(ls, tmp_path)
    rows = [json.loads(line) for line in (res.run_dir / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in rows if "loss" in r]
    assert losses[-1] < losses[0]
    rep = R.analyse_run(res.run_dir)
    A, B, Bw = double_integrator()
    K2, _ = dlqr(A, B, EYE2, EYE1)
    Ks = np.asarray(rep["gain_history"]["K"])
    assert len(Ks) == 4
    assert np.linalg.norm(Ks[-1] - K2) < np.linalg.norm(Ks[0] - K2)
    on_disk = json.loads((res.run_dir / "report.json").read_text())
    np.testing.assert_allclose(on_disk["gain_K"], rep["gain_K"])
    assert on_disk["h2_norm"] == pytest.approx(
        h2_norm(*closed_loop(A, B, Bw, np.asarray(rep["gain_K"]), EYE2, EYE1))
    )
    assert on_disk["hinf_norm"] > on_disk["h2_norm"]
