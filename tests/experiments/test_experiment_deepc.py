"""Issue 10: DeePC as a black-box QP policy (specs deepc_double_integrator, deepc_msd).

References: the true-model MPC closed loop (exact data), the rank of Willems' fundamental lemma
(L·nu + nx), central finite differences of the closed-loop loss in log λ_g, log λ_y."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from e2eqp_cli.errors import SpecError
from e2eqp_cli.experiments import deepc as X
from e2eqp_cli.rollout import rollout
from e2eqp_cli.sampling import sample_batch


def test_noise_free_deepc_has_the_closed_loop_cost_of_true_model_mpc():
    eq = X.equivalence(fleet=4, T=30)
    assert eq["rel_max"] < 1e-4, eq
    assert eq["u_max_diff"] < 1e-4
    # and the costs are not trivially equal: a different policy (hand-picked λ's) is far off
    hand = X.build("deepc_double_integrator.yaml", ["policy.data.noise_std=0", "estimator.measurement_noise=0"])
    Jh, _ = X.fleet_costs(hand, 4, 12345, T=30)
    assert abs(Jh.mean() - eq["J_mpc"]) / eq["J_mpc"] > 1e-2


def test_data_report_rank_conditions():
    exact = X.build("deepc_double_integrator.yaml", X.EXACT).policy.data_report
    noisy = X.build("deepc_double_integrator.yaml").policy.data_report
    msd = X.build("deepc_msd.yaml").policy.data_report
    # double integrator: T_ini + N = 13, nu = 1, nx = 2 -> the LTI trajectory space has dimension 15
    assert exact["lti_rank"] == 13 * 1 + 2 == exact["data_rank"]
    assert exact["input_hankel_rank"] == exact["input_pe_order"] == 13 + 2
    assert noisy["data_rank"] > noisy["lti_rank"]  # noise fills the Hankel matrix
    assert msd["lti_rank"] == 16 + 2 and msd["data_rank"] > msd["lti_rank"]  # nonlinearity does too
    assert msd["columns"] == 150 - 16 + 1


def test_hand_picked_weights_are_the_stated_defaults():
    for spec in ("deepc_double_integrator.yaml", "deepc_msd.yaml"):
        w = X.weights(X.build(spec))
        assert np.allclose(w["Q"], 1.0) and np.allclose(w["R"], 0.1)
        assert w["lambda_g"] == pytest.approx(100.0) and w["lambda_y"] == pytest.approx(1e5)


def test_closed_loop_gradient_matches_finite_differences():
    exp = X.build("deepc_double_integrator.yaml")
    T = 6
    batch = sample_batch(exp.spec, exp.plant, n_plants=1, n_rollouts=3, T=T, gen=torch.Generator().manual_seed(3))
    pol = exp.policy
    pol.solver_options = {"tol": 1e-13}  # the finite differences see the solver's residuals

    def loss():
        return exp.loss(rollout(exp.plant, pol, exp.estimator, batch, T, warm_start=False)).mean()

    params = [pol.log_lambda_g, pol.log_lambda_y]
    L = loss()
    grads = torch.autograd.grad(L, params)
    eps = 1e-4
    for p, g in zip(params, grads, strict=True):
        with torch.no_grad():
            p += eps
            Lp = loss()
            p -= 2 * eps
            Lm = loss()
            p += eps
        fd = (Lp - Lm) / (2 * eps)
        assert abs(float(g)) > 1e-6
        assert float(g) == pytest.approx(float(fd), rel=1e-4, abs=1e-9)


def test_history_length_and_data_length_errors():
    with pytest.raises(SpecError, match=r"estimator.T_ini \(2\) must equal policy.T_ini \(3\)"):
        X.build("deepc_double_integrator.yaml", ["estimator.T_ini=2"])
    with pytest.raises(SpecError, match="policy.data.length = 20 is too short"):
        X.build("deepc_double_integrator.yaml", ["policy.data.length=20"])
    with pytest.raises(SpecError, match="observes the input-output history"):
        X.build("deepc_double_integrator.yaml", ["estimator={kind: none}"])


@pytest.mark.slow
def test_reproduce_quick(tmp_path):
    from e2eqp_cli.reproduce import Context

    res = X.reproduce(Context(out_dir=tmp_path, quick=True, force=True, log=lambda s: None))
    assert all(c["holds"] for c in res["claims"]), res["claims"]
    assert res["figures"][0].exists()
