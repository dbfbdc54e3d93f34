"""The Gymnasium black-box plant against Gymnasium itself and against our differentiable pendulum
(the same dynamics): one step, a closed-loop episode's return, episode ends, refusals, and the
CLI end to end (train with ES, eval's `return` metric, the MCAP log)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from e2eqp_cli.assemble import build_experiment
from e2eqp_cli.cli import app
from e2eqp_cli.config import load_spec
from e2eqp_cli.errors import SpecError
from e2eqp_cli.estimators import NoEstimator
from e2eqp_cli.logs.mcap import read_mcap
from e2eqp_cli.plants import make_plant
from e2eqp_cli.rollout import Loss, rollout
from e2eqp_cli.sampling import sample_batch

ROOT = Path(__file__).resolve().parents[2]
GYM_SPEC = ROOT / "specs" / "gym_pendulum.yaml"
TINY = ["train.iterations=2", "train.rollouts=2", "objective.horizon=20", "train.gradient={kind: es, pairs: 2, sigma: 0.05}",
        "eval.fleet=3", "eval.horizon=20", "log.every=1"]
runner = CliRunner()


def test_pendulum_model_steps_as_the_environment():
    """Our torch pendulum reproduces Pendulum-v1's step from the environment's own state."""
    env = gym.make("Pendulum-v1")
    env.reset(seed=4)
    plant = make_plant("pendulum")
    rng = np.random.default_rng(0)
    for _ in range(60):
        th, thd = env.unwrapped.state
        u = rng.uniform(-3, 3, size=1).astype(np.float32)  # beyond ±2: both saturate
        obs, r, *_ = env.step(u)
        x = torch.tensor([[th, thd]], dtype=torch.float64)
        xn = plant.step(x, torch.tensor([[float(u[0])]], dtype=torch.float64))[0]
        assert np.allclose(xn.numpy(), env.unwrapped.state, rtol=1e-6, atol=1e-6)  # the env steps in float32
        th_w = (th + np.pi) % (2 * np.pi) - np.pi
        uc = float(np.clip(u[0], -2, 2))
        assert np.isclose(r, -(th_w**2 + 0.1 * thd**2 + 0.001 * uc**2), rtol=1e-6)


def _projection(features, plant, seed=0):
    from e2eqp_cli.config.schema import BoundsSpec, ProjectionPolicy
    from e2eqp_cli.policies import make_policy

    spec = ProjectionPolicy(structure="projection", hidden=8, features=features, init_scale=1.0, output_scale=2.0,
                            input_bounds=BoundsSpec(from_plant=True))  # R weights the applied (saturated) torque
    return make_policy(spec, plant, generator=torch.Generator().manual_seed(seed))


def test_episode_return_through_the_environment_equals_the_model_loss():
    """The same projection QP closed around Pendulum-v1 (through the black-box plant) and around
    our model from the same initial states: −return equals the quadratic loss
    Q = diag(1, 0.1), R = 0.001 (θ wrapped)."""
    ls = load_spec(GYM_SPEC, ["objective.horizon=40"])
    exp = build_experiment(ls)
    gen = torch.Generator().manual_seed(0)
    batch = sample_batch(ls.spec, exp.plant, n_plants=1, n_rollouts=5, T=40, gen=gen)
    model = make_plant("pendulum")
    pol_env = _projection(["cos_theta", "sin_theta", "theta_dot"], exp.plant)
    pol_model = _projection(["cos(theta)", "sin(theta)", "theta_dot"], model)
    pol_model.load_state_dict(pol_env.state_dict())
    with torch.no_grad():
        traj = rollout(exp.plant, pol_env, NoEstimator(), batch, 40)
        ret = traj.reward.sum(0)
        assert torch.allclose(exp.loss(traj), -0.001 * ret)  # the spec's loss: scale 0.001
        obs0 = traj.x[0]
        x0 = torch.stack([torch.atan2(obs0[:, 1], obs0[:, 0]), obs0[:, 2]], 1)
        mls = load_spec(text="name: m\nplant: {kind: pendulum}\npolicy: {structure: mlp}\nobjective:\n  horizon: 40\n"
                        "  loss: {Q: [1.0, 0.1], R: 0.001, wrap: [theta]}\n")
        mbatch = sample_batch(mls.spec, model, n_plants=1, n_rollouts=5, T=40, gen=torch.Generator().manual_seed(0))
        mbatch.x0 = x0
        mtraj = rollout(model, pol_model, NoEstimator(), mbatch, 40)
        J = Loss(mls.spec.objective.loss, model)(mtraj)
    # the environment's observation is float32: agreement to its precision over 40 steps
    assert torch.allclose(-ret, J, rtol=1e-4, atol=1e-4), (-ret, J)
    assert float(ret.std()) > 1.0  # five different episodes
    assert bool(traj.alive.all())


def test_seeds_make_rollouts_reproducible_and_episode_end_is_masked():
    ls = load_spec(GYM_SPEC, ["plant.max_episode_steps=10", "objective.horizon=15"])
    exp = build_experiment(ls)
    b1 = sample_batch(ls.spec, exp.plant, n_plants=1, n_rollouts=3, T=15, gen=torch.Generator().manual_seed(1))
    b2 = sample_batch(ls.spec, exp.plant, n_plants=1, n_rollouts=3, T=15, gen=torch.Generator().manual_seed(1))
    with torch.no_grad():
        t1 = rollout(exp.plant, exp.policy, exp.estimator, b1, 15)
        t2 = rollout(exp.plant, exp.policy, exp.estimator, b2, 15)
    assert torch.equal(t1.x, t2.x) and torch.equal(t1.reward, t2.reward)
    assert t1.alive.sum(0).tolist() == [10, 10, 10]
    assert bool((t1.reward[10:] == 0).all()) and bool((t1.reward[:10] < 0).all())
    assert torch.equal(t1.x[10], t1.x[15])  # held at the episode's last observation
    assert not torch.equal(t1.x[9], t1.x[10])


def test_bounds_names_and_refusals():
    plant = make_plant("gymnasium", {"id": "Pendulum-v1", "observation_names": ["c", "s", "w"]})
    lo, hi = plant.input_bounds()
    assert lo.tolist() == [-2.0] and hi.tolist() == [2.0]
    assert plant.state_names == ("c", "s", "w") and plant.input_names == ("act0",) and plant.dt == 0.05
    with pytest.raises(SpecError, match=r"stateful black box.*es or spsa"):
        plant.step(torch.zeros(1, 3), torch.zeros(1, 1))
    with pytest.raises(SpecError, match=r"no model to linearize"):
        plant.linearize(torch.zeros(3), torch.zeros(1))
    with pytest.raises(SpecError, match=r"`CartPole-v1` has a Discrete action space; a QP policy needs a continuous"):
        make_plant("gymnasium", {"id": "CartPole-v1"})
    with pytest.raises(SpecError, match=r"observation_names: `Pendulum-v1` has 3 entries, got 2 names"):
        make_plant("gymnasium", {"id": "Pendulum-v1", "observation_names": ["c", "s"]})
    with pytest.raises(SpecError, match=r"`Pendulm-v1` is not a registered Gymnasium environment\. Did you mean `Pendulum-v1`\?"):
        load_spec(GYM_SPEC, ["plant.id=Pendulm-v1"])
    with pytest.raises(SpecError, match=r"initial_state: `gymnasium` \(Pendulum-v1\) draws its initial states itself"):
        ls = load_spec(GYM_SPEC, ["initial_state.operating_point=down"])
        sample_batch(ls.spec, build_experiment(ls).plant, n_plants=1, n_rollouts=1, T=2, gen=torch.Generator())
    with pytest.raises(SpecError, match=r"disturbance: `gymnasium` \(Pendulum-v1\) has no disturbance input"):
        ls = load_spec(GYM_SPEC, ["disturbance={kind: gaussian, std: 0.1}"])
        sample_batch(ls.spec, build_experiment(ls).plant, n_plants=1, n_rollouts=1, T=2, gen=torch.Generator())
    # `id` next to `kind` and `id` under params are the same spec
    a = load_spec(GYM_SPEC).spec.plant
    b = load_spec(text=GYM_SPEC.read_text().replace("  id: Pendulum-v1\n", "  params: {id: Pendulum-v1}\n")).spec.plant
    assert a == b and a.params["id"] == "Pendulum-v1"


def test_missing_gymnasium_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "gymnasium", None)  # import gymnasium -> ImportError
    with pytest.raises(SpecError, match=r"needs the gymnasium package.*pip install 'e2eqp-cli\[gym\]'"):
        make_plant("gymnasium", {"id": "Pendulum-v1"})


def test_cli_train_es_eval_return_and_mcap(tmp_path):
    out = str(tmp_path / "runs")
    sets = sum((["--set", s] for s in TINY), [])
    res = runner.invoke(app, ["train", str(GYM_SPEC), "--out", out, "-q", *sets])
    assert res.exit_code == 0, res.output
    run = next((tmp_path / "runs" / "gym_pendulum").iterdir())
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["sim_steps"] for r in rows] == [5 * 2 * 20] * 2  # (1 + 2·2) θ × 2 episodes × 20 steps
    assert all(np.isfinite(r["grad_norm"]) for r in rows)
    back = read_mcap(run / "rollouts.mcap")
    assert any("state" in t for t in back["topics"])
    res = runner.invoke(app, ["eval", str(run)])
    assert res.exit_code == 0, res.output
    from e2eqp_cli.runs import RunDir

    ev = json.loads(RunDir(run).eval_json.read_text())
    st = ev["metrics"]["return"]
    assert ev["fleet"] == 3 and set(st) >= {"mean", "median", "p95", "p99", "max"}
    assert np.isclose(st["mean"], -1000 * ev["metrics"]["J"]["mean"])  # J = −0.001·return
    assert ev["experiment"]["episodes"] == 3 and ev["metrics"]["episode_length"]["mean"] == 20
    # determinism: the same spec and seed give the same metrics
    res = runner.invoke(app, ["train", str(GYM_SPEC), "--out", str(tmp_path / "b"), "-q", *sets])
    rows_b = [json.loads(x) for x in next((tmp_path / "b" / "gym_pendulum").iterdir()).joinpath("metrics.jsonl").read_text().splitlines()]
    strip = lambda rs: [{k: v for k, v in r.items() if k != "time_s"} for r in rs]  # noqa: E731
    assert strip(rows) == strip(rows_b)


def test_trained_policy_as_a_gymnasium_agent(tmp_path):
    """PolicyAgent in a plain Gymnasium loop reproduces the returns `e2eqp eval` computes for the
    same reset seeds; batched calls equal single ones."""
    from e2eqp_cli.agent import PolicyAgent
    from e2eqp_cli.evaluate import evaluate_experiment
    from e2eqp_cli.train import run_training

    res = run_training(load_spec(GYM_SPEC, TINY[:4]), tmp_path)
    agent = PolicyAgent.from_run(res.run_dir)
    traj, _, batch = evaluate_experiment(agent.exp, fleet=3, seed=11, T=50)
    env = gym.make("Pendulum-v1")
    for b, seed in enumerate(batch.seeds.tolist()):
        obs, _ = env.reset(seed=seed)
        ret = 0.0
        for _ in range(50):
            obs, r, term, trunc, _ = env.step(agent(obs))
            ret += float(r)
        assert ret == pytest.approx(float(traj.reward[:, b].sum()), rel=1e-9)
    obs = np.random.default_rng(0).uniform(-1, 1, size=(5, 3))
    a = agent(obs)
    assert a.shape == (5, 1) and a.dtype == np.float32 and np.all(np.abs(a) <= 2.0)
    assert np.array_equal(np.stack([agent(o) for o in obs]), a)
    assert agent.action_space.contains(a[0])
    with pytest.raises(Exception, match=r"obs: expected shape \(3,\) or \(B, 3\), got \(2, 4\)"):
        agent(np.zeros((2, 4)))
    with pytest.raises(SpecError, match=r"no trained run with a checkpoint"):
        PolicyAgent.from_run(GYM_SPEC, tmp_path / "nothing")


def test_async_vectorization_gives_the_sync_rollout():
    ls = load_spec(GYM_SPEC, ["objective.horizon=5"])
    la = load_spec(GYM_SPEC, ["objective.horizon=5", "plant.vectorization=async"])
    out = []
    for spec in (ls, la):
        exp = build_experiment(spec)
        batch = sample_batch(spec.spec, exp.plant, n_plants=1, n_rollouts=2, T=5, gen=torch.Generator().manual_seed(0))
        with torch.no_grad():
            out.append(rollout(exp.plant, exp.policy, exp.estimator, batch, 5))
        exp.plant.close()
    assert torch.equal(out[0].x, out[1].x) and torch.equal(out[0].reward, out[1].reward)


def test_core_package_does_not_import_the_black_box_simulators():
    import subprocess

    code = (
        "import sys; from e2eqp_cli.config import load_spec; from e2eqp_cli.assemble import build_experiment; "
        f"ls = load_spec({str(ROOT / 'tests' / 'assets' / 'di_projection.yaml')!r}); build_experiment(ls); "
        "import e2eqp_cli.gradients, e2eqp_cli.agent; "
        "bad = [m for m in ('gymnasium', 'mujoco') if m in sys.modules]; assert not bad, bad"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
