"""CartPole swing-up (§IV-B): the projection QP and the ReLU network are one policy class.

Fast tests: the two specs are the same experiment but for the structure; copied weights give the
same actions (1e-8) along whole closed-loop trajectories, both ways; the QP's active sets are the
ReLU's sign patterns (numpy reference); a few training steps of each structure from the same seed
give the same weights; the upright metric against an LQR closed loop (scipy DARE reference).
The full trainings to the success criterion are marked slow (and run in `reproduce`)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
import torch

from e2eqp_cli.assemble import build_experiment
from e2eqp_cli.config import load_spec
from e2eqp_cli.errors import SpecError
from e2eqp_cli.evaluate import cartpole_metrics
from e2eqp_cli.experiments import cartpole as cp

SPECS = Path(__file__).resolve().parents[2] / "specs"


def load(key: str, overrides=()):
    return load_spec(SPECS / cp.SPECS[key], list(overrides))


def exp(key: str, overrides=()):
    return build_experiment(load(key, overrides))


def test_specs_are_the_same_experiment_but_for_the_structure():
    a, b = (load(k).spec.model_dump(mode="json") for k in ("projection", "relu"))
    assert (a["policy"].pop("structure"), b["policy"].pop("structure")) == ("projection", "mlp")
    for d in (a, b):
        d.pop("name"), d.pop("description")
    assert a == b
    s = load("projection").spec
    assert s.train.rollouts == 128 and s.train.plants == 1  # B = 128
    assert s.eval.horizon * s.plant.params["dt"] == pytest.approx(10.0) and s.eval.fleet == 1000
    assert s.eval.metrics == ["cartpole_upright"] and s.eval.initial_state.operating_point == "down"
    loss = s.objective.loss
    assert loss.terminal == "dare" and loss.terminal_operating_point == "upright" and loss.wrap == ["theta"]
    assert loss.reference[2] == pytest.approx(math.pi)
    assert s.train.curriculum is not None and s.train.curriculum.horizons == sorted(s.train.curriculum.horizons)


def test_same_seed_gives_the_same_initial_weights():
    p, r = exp("projection").policy, exp("relu").policy
    for k, v in p.state_dict().items():
        assert torch.equal(v, r.state_dict()[k]), k


def _random_pair(scale=2.0):
    ov = [f"policy.init_scale={scale}", "seed=3"]
    return exp("projection", ov), exp("relu", ov)


@pytest.mark.parametrize("direction", ["projection->relu", "relu->projection"])
def test_copied_weights_give_the_same_actions_along_a_trajectory(direction):
    ep, er = _random_pair()
    src, dst = (ep, er) if direction.startswith("projection") else (er, ep)
    with torch.no_grad():  # make the source differ from the target's own initial weights
        for v in src.policy.learnable().values():
            v.add_(0.3 * torch.randn_like(v))
    r = cp.equivalence(src, dst, cp.FIVE_X0, 200)
    assert r["max_action_gap"] < 1e-8 and r["same_active_sets"]
    for k, v in src.policy.state_dict().items():
        assert torch.equal(v, dst.policy.state_dict()[k])
    # the fixture exercises both branches of the projection: units on and off, several regions
    tr = cp.closed_loop(src, cp.FIVE_X0, 200)
    pat = cp.active_patterns(ep.policy, tr.obs)
    assert pat.any() and (~pat).any() and cp.count_regions(pat) > 5


def test_qp_active_sets_are_the_relu_sign_patterns_numpy_reference():
    ep, er = _random_pair()
    rng = np.random.default_rng(0)
    x = rng.uniform([-1, -2, -math.pi, -5], [1, 2, math.pi, 5], size=(500, 4))
    obs = torch.tensor(x)
    W1, b1 = ep.policy.W1.detach().numpy(), ep.policy.b1.detach().numpy()
    phi = np.stack([x[:, 0], x[:, 1], np.sin(x[:, 2]), np.cos(x[:, 2]), x[:, 3]], 1)
    on = phi @ W1.T + b1 > 0
    assert (cp.active_patterns(ep.policy, obs) == on).all()
    assert (cp.active_patterns(er.policy, obs) == on).all()
    W2, b2 = ep.policy.W2.detach().numpy(), ep.policy.b2.detach().numpy()
    u = np.clip(ep.policy.output_scale * (np.maximum(phi @ W1.T + b1, 0) @ W2.T + b2), -20, 20)
    np.testing.assert_allclose(cp.actions(ep.policy, obs).numpy(), u, atol=1e-10)
    assert cp.count_regions(on) == len({tuple(row) for row in on})


def test_count_regions_and_copy_errors():
    assert cp.count_regions(np.array([[1, 0], [1, 0], [0, 0], [0, 1]], bool)) == 3
    a = exp("projection").policy
    b = exp("relu", ["policy.hidden=8"]).policy
    with pytest.raises(SpecError, match=r"`W1` is \(32, 5\) in the source, \(8, 5\) in the target"):
        cp.copy_weights(a, b)


def test_a_few_training_steps_of_both_structures_give_the_same_weights(tmp_path):
    from e2eqp_cli.train import run_training

    ov = ["train.iterations=3", "train.curriculum.horizons=[8]", "train.curriculum.iterations=[3]",
          "train.rollouts=16", "log.rollouts=0"]
    runs = {k: run_training(load(k, ov), tmp_path) for k in ("projection", "relu")}
    sd = {k: torch.load(r.run_dir / "checkpoint.pt", weights_only=False)["model"]["policy"] for k, r in runs.items()}
    init = exp("projection").policy.state_dict()
    assert not torch.allclose(sd["projection"]["W1"], init["W1"])  # it did train
    for k in sd["projection"]:  # the QP's implicit gradient equals the ReLU's
        torch.testing.assert_close(sd["projection"][k], sd["relu"][k], rtol=0, atol=1e-9)


def _lqr_policy(e):
    x0, u0 = e.plant.operating_point("upright")
    A, B, _ = e.plant.linearize(torch.as_tensor(x0), torch.as_tensor(u0))
    A, B = A.numpy(), B.numpy()
    P = scipy.linalg.solve_discrete_are(A, B, np.diag([1.0, 1.0, 10.0, 1.0]), np.eye(1))
    K = np.linalg.solve(np.eye(1) + B.T @ P @ B, B.T @ P @ A)

    class LQR(torch.nn.Module):
        def forward(self, obs, warm_start=None):
            e_ = obs - torch.as_tensor(x0)
            return -(e_ @ torch.as_tensor(K).T).clamp(-20, 20), None

    return LQR()


def test_upright_metric_against_lqr_and_the_hanging_pendulum():
    e = exp("relu")
    near_up = [[0.0, 0.0, math.pi + d, 0.0] for d in (-0.15, 0.1, 0.2)]
    tr = cp.closed_loop(e, near_up, 200, policy=_lqr_policy(e))
    assert cp.upright(tr, e.plant.dt).all()
    assert cartpole_metrics(e, tr, e.spec)[1]["success_rate"] == 1.0

    class Zero(torch.nn.Module):
        def forward(self, obs, warm_start=None):
            return torch.zeros(obs.shape[0], 1, dtype=obs.dtype), None

    tr0 = cp.closed_loop(e, cp.FIVE_X0 + near_up, 200, policy=Zero())
    ok = cp.upright(tr0, e.plant.dt)
    assert not ok.any()  # unforced: hanging stays down, upright falls
    assert cartpole_metrics(e, tr0, e.spec)[1]["success_rate"] == 0.0


@pytest.mark.slow
@pytest.mark.parametrize("key", ["projection", "relu"])
def test_full_training_swings_up(key, tmp_path):
    from e2eqp_cli.evaluate import run_evaluation
    from e2eqp_cli.train import run_training

    torch.set_num_threads(1)
    res = run_training(load(key), tmp_path)
    ev = run_evaluation(res.run_dir, tmp_path)
    print(f"{key}: training {res.wall_s:.0f} s, success {ev.summary['experiment']['success_rate']:.3f}")
    assert ev.summary["experiment"]["success_rate"] >= cp.SUCCESS_TARGET
