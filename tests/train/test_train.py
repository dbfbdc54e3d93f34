"""Training end to end: the loss falls, determinism, gradients of the whole rollout loss against
finite differences, MCAP round trip, and kill + resume."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from e2eqp_cli.assemble import build_experiment
from e2eqp_cli.config import load_spec
from e2eqp_cli.logs.mcap import read_mcap
from e2eqp_cli.logs.rollouts import log_rollouts
from e2eqp_cli.objective import batch_loss
from e2eqp_cli.sampling import sample_batch
from e2eqp_cli.train import run_training

ROOT = Path(__file__).resolve().parents[2]
SPEC = ROOT / "tests" / "assets" / "di_projection.yaml"


def metrics(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_same_spec_and_seed_give_identical_metrics(tmp_path):
    a = run_training(load_spec(SPEC, ["train.iterations=6"]), tmp_path / "a")
    b = run_training(load_spec(SPEC, ["train.iterations=6"]), tmp_path / "b")
    strip = lambda rows: [{k: v for k, v in r.items() if k != "time_s"} for r in rows]  # noqa: E731
    assert strip(metrics(a.run_dir)) == strip(metrics(b.run_dir))
    c = run_training(load_spec(SPEC, ["train.iterations=6", "seed=2"]), tmp_path / "c")
    assert strip(metrics(c.run_dir)) != strip(metrics(a.run_dir))


def test_projection_policy_loss_falls(tmp_path):
    res = run_training(load_spec(SPEC, ["train.iterations=40"]), tmp_path)
    rows = metrics(res.run_dir)
    assert rows[-1]["loss"] < 0.5 * rows[0]["loss"], (rows[0]["loss"], rows[-1]["loss"])


def test_rollout_loss_gradient_matches_finite_differences():
    ls = load_spec(SPEC, ["objective.horizon=8", "train.rollouts=4"])
    exp = build_experiment(ls)
    gen = torch.Generator().manual_seed(3)
    batch = sample_batch(ls.spec, exp.plant, n_plants=1, n_rollouts=4, T=8, gen=gen)
    params = exp.parameters()
    L, *_ = batch_loss(exp, batch, 8)
    grads = torch.autograd.grad(L, list(params.values()))
    _assert_matches_central_differences(exp, batch, 8, params, grads, per_param=4)


def _assert_matches_central_differences(exp, batch, T, params, grads, per_param):
    """Central differences of the batch loss at about `per_param` entries of each parameter."""
    h = 1e-6
    for (name, p), g in zip(params.items(), grads):
        flat = p.detach().view(-1)
        for k in range(0, flat.numel(), max(1, flat.numel() // per_param)):
            with torch.no_grad():
                old = flat[k].item()
                flat[k] = old + h
                Lp = float(batch_loss(exp, batch, T)[0])
                flat[k] = old - h
                Lm = float(batch_loss(exp, batch, T)[0])
                flat[k] = old
            fd = (Lp - Lm) / (2 * h)
            assert abs(fd - g.view(-1)[k].item()) <= 1e-6 * max(1.0, abs(fd)), (name, k, fd, g.view(-1)[k].item())


def test_mcap_round_trip(tmp_path):
    ls = load_spec(SPEC, ["objective.horizon=12"])
    exp = build_experiment(ls)
    batch = sample_batch(ls.spec, exp.plant, n_plants=1, n_rollouts=3, T=12, gen=torch.Generator().manual_seed(0))
    L, J, traj, _ = batch_loss(exp, batch, 12)
    path = tmp_path / "r.mcap"
    log_rollouts(exp, traj, J.detach(), path, {"spec": "x: 1"}, "test", 3)
    back = read_mcap(path)
    assert back["metadata"]["e2eqp"]["spec"] == "x: 1"
    for i in range(3):
        st = back["topics"][f"/rollout/test/{i}/state"]
        arr = np.stack([st["position"], st["velocity"]], 1)
        np.testing.assert_array_equal(arr, traj.x[:, i].detach().numpy())
        u = back["topics"][f"/rollout/test/{i}/input"]
        np.testing.assert_array_equal(u["u"], traj.u[:, i, 0].detach().numpy())
        assert back["schemas"][f"/rollout/test/{i}/state"] == "e2eqp.state"
        assert back["topics"][f"/rollout/test/{i}/loss"]["J"][0] == pytest.approx(float(J[i].detach()))
        assert np.allclose(np.diff(st["log_time"]), 0.1e9)


def test_kill_midway_then_resume(tmp_path):
    out = tmp_path / "runs"
    cmd = [sys.executable, "-m", "e2eqp_cli.cli", "train", str(SPEC), "--out", str(out), "-q",
           "--set", "train.iterations=150", "--set", "train.checkpoint_every=5", "--set", "log.every=5"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.time() + 60
    run_dir = None
    while time.time() < deadline:
        runs = list((out / "di_projection").glob("*")) if (out / "di_projection").exists() else []
        if runs and (runs[0] / "checkpoint.pt").exists() and len((runs[0] / "metrics.jsonl").read_text().splitlines()) > 12:
            run_dir = runs[0]
            break
        time.sleep(0.1)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert run_dir is not None, "training did not start in time"
    rows = metrics(run_dir)
    assert len(rows) >= 12
    back = read_mcap(run_dir / "rollouts.mcap")
    assert any(t.endswith("/state") for t in back["topics"])
    ck = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert ck["iteration"] % 5 == 0 and ck["iteration"] > 0
    res = run_training(load_spec(SPEC, ["train.iterations=150", "train.checkpoint_every=5", "log.every=5"]),
                       out, resume=run_dir)
    rows = metrics(run_dir)
    its = [r["iteration"] for r in rows if "iteration" in r]
    assert its == list(range(150)), "resumed run continues exactly where the checkpoint was"
    assert res.final_loss < rows[0]["loss"]
    topics = read_mcap(run_dir / "rollouts.mcap")["topics"]
    assert "/rollout/train/it0/0/state" in topics, "rollouts logged before the kill survive the resume"
    assert "/rollout/train/it149/0/state" in topics


def test_constrained_mpc_trains_below_threshold(tmp_path):
    """Issue contract: a small double-integrator MPC spec trains from `e2eqp train` quickly and its
    loss falls below a threshold that the untrained policy does not meet (fixed seed)."""
    from e2eqp_cli.evaluate import run_evaluation

    spec = ROOT / "tests" / "assets" / "di_mpc.yaml"
    untrained = run_evaluation(spec, tmp_path, fleet=256, untrained=True).summary["metrics"]["J"]["mean"]
    res = run_training(load_spec(spec), tmp_path)
    trained = run_evaluation(res.run_dir, tmp_path, fleet=256).summary["metrics"]["J"]["mean"]
    assert untrained > 80.0, untrained
    assert trained < 40.0, trained
    rows = metrics(res.run_dir)
    assert all(r["qp_failures"] == 0 for r in rows)


def test_nan_guard_skips_the_step_and_keeps_parameters(tmp_path, monkeypatch):
    """A non-finite loss never trains on: the step is skipped, θ kept, the lr halved, and it is said."""
    from e2eqp_cli import objective as ob

    real = ob.QuadraticLoss.__call__
    calls = {"n": 0}

    def flaky(self, traj):
        calls["n"] += traj.u.requires_grad  # the training rollouts (not validate's trajectory of zeros)
        J = real(self, traj)
        return J * float("nan") if calls["n"] in (3, 4) else J

    monkeypatch.setattr(ob.QuadraticLoss, "__call__", flaky)
    res = run_training(load_spec(SPEC, ["train.iterations=6", "log.rollouts=0"]), tmp_path)
    rows = metrics(res.run_dir)
    assert [r.get("skipped") for r in rows][2:4] == ["non-finite loss", "non-finite loss"]
    assert rows[3]["lr_scale"] == 0.25
    assert any("step skipped" in n for n in res.notes)
    ck = torch.load(res.run_dir / "checkpoint.pt", weights_only=False)
    assert all(torch.isfinite(v).all() for v in ck["params"].values())


def test_divergence_is_a_failed_run(tmp_path, monkeypatch):
    from e2eqp_cli import objective as ob
    from e2eqp_cli.errors import RunError

    monkeypatch.setattr(ob.QuadraticLoss, "__call__", lambda self, traj: traj.x[-1, :, 0] * float("nan"))
    with pytest.raises(RunError, match="training diverged: 10 consecutive iterations skipped"):
        run_training(load_spec(SPEC, ["train.iterations=20", "log.rollouts=0"]), tmp_path)


MPC_SPEC = """
name: scoped_mpc
plant: {kind: double_integrator, params: {dt: 0.1}}
initial_state: {states: {position: {uniform: [-3, 3]}, velocity: {uniform: [-1, 1]}}}
policy:
  structure: mpc
  horizon: 8
  cost: {Q: [1.0, 1.0], R: 1.0, P: [1.0, 1.0]}
  input_bounds: {lo: [-1.0], hi: [1.0]}
  state_bounds: {states: [velocity], lo: [-0.8], hi: [0.8]}
  model: {learn: [A, B]}
  learn: [Q, R, P]
objective: {horizon: 10, loss: {kind: quadratic, Q: [1.0, 0.1], R: 0.01}}
train: {rollouts: 6}
"""


def test_mpc_rollout_gradient_with_theta_terms_built_once_per_rollout(monkeypatch):
    """Inside a rollout the MPC builds H, G and the condensed maps once (rollout_scope); the loss
    and every parameter's gradient equal those of building them at every step, and match
    central finite differences (learned Q, R, P and model A, B; input and soft state bounds)."""
    import contextlib

    from e2eqp_cli.policies.base import Policy

    ls = load_spec(None, [], text=MPC_SPEC)
    exp = build_experiment(ls)
    batch = sample_batch(ls.spec, exp.plant, n_plants=1, n_rollouts=6, T=10, gen=torch.Generator().manual_seed(1))
    params = exp.parameters()
    assert sorted(params) == ["policy.A_param", "policy.B_param", "policy.Pw.log_diag",
                              "policy.Qw.log_diag", "policy.Rw.log_diag"]
    assert exp.policy.nb == 1  # the soft state bound: general rows and a slack
    calls = []
    real = type(exp.policy)._theta_terms
    monkeypatch.setattr(type(exp.policy), "_theta_terms", lambda self, c: calls.append(1) or real(self, c))
    L1, _, traj, _ = batch_loss(exp, batch, 10)
    assert len(calls) == 1  # once for the rollout, not once per step
    assert bool((traj.qp_status == 0).all())
    g1 = torch.autograd.grad(L1, list(params.values()))
    monkeypatch.setattr(Policy, "rollout_scope", lambda self: contextlib.nullcontext())
    calls.clear()
    L2, *_ = batch_loss(exp, batch, 10)
    assert len(calls) == 10
    g2 = torch.autograd.grad(L2, list(params.values()))
    assert abs(float(L1) - float(L2)) <= 1e-12 * abs(float(L2))
    for a, b in zip(g1, g2):
        assert float((a - b).abs().max()) <= 1e-10 * (1 + float(b.abs().max()))
    monkeypatch.undo()
    _assert_matches_central_differences(exp, batch, 10, params, g1, per_param=3)


def test_rollout_scope_is_reentrant_and_keyed_by_grad_mode():
    exp = build_experiment(load_spec(None, [], text=MPC_SPEC))
    pol, made = exp.policy, []
    make = lambda: made.append(1) or torch.ones(1)  # noqa: E731
    with pol.rollout_scope():
        a = pol.scoped("k", make)
        with pol.rollout_scope():  # an inner scope shares the outer one's cache
            assert pol.scoped("k", make) is a
        assert pol.scoped("k", make) is a and len(made) == 1
        with torch.no_grad():
            assert pol.scoped("k", make) is not a and len(made) == 2
    assert pol.scoped("k", make) is not a and len(made) == 3  # outside: never cached


FIXED_BATCH_SPEC = """
name: fixed_batch
plant: {kind: double_integrator, params: {dt: 0.1}, randomize: {input_gain: {uniform: [0.7, 1.3]}}}
initial_state: {states: {position: {uniform: [-1, 1]}, velocity: {uniform: [-1, 1]}}}
policy: {structure: mpc, horizon: 5, cost: {Q: [1.0, 1.0], R: 1.0, P: [1.0, 1.0]}, learn: [Q, R, P]}
objective: {horizon: 12, loss: {kind: quadratic, Q: 1.0, R: 1.0}, over_plants: {kind: entropic, beta: 1.0}}
train: {iterations: 8, plants: 2, rollouts: 4, lr: 0.1, lr_schedule: cosine, checkpoint_every: 4}
log: {rollouts: 0}
"""


@pytest.mark.parametrize("resample", [False, True])
def test_resume_is_exact(tmp_path, resample):
    """N iterations straight and N/2 + a kill + resume end at the same θ, with one fixed batch
    (`train.resample: false`, where a resume used to draw a different batch) and with fresh ones."""
    sets = [f"train.resample={str(resample).lower()}"]
    straight = run_training(load_spec(None, sets, text=FIXED_BATCH_SPEC), tmp_path / "a")

    class Kill(Exception):
        pass

    def kill_after_the_checkpoint(step, metrics):
        if step == 6:  # the checkpoint of iteration 4 is written, iteration 5's row too
            raise Kill

    with pytest.raises(Kill):
        run_training(load_spec(None, sets, text=FIXED_BATCH_SPEC), tmp_path / "b", progress=kill_after_the_checkpoint)
    (run_dir,) = (tmp_path / "b" / "fixed_batch").iterdir()
    assert torch.load(run_dir / "checkpoint.pt", weights_only=False)["iteration"] == 4
    resumed = run_training(load_spec(None, sets, text=FIXED_BATCH_SPEC), tmp_path / "b", resume=run_dir)
    a = torch.load(straight.run_dir / "checkpoint.pt", weights_only=False)["params"]
    b = torch.load(resumed.run_dir / "checkpoint.pt", weights_only=False)["params"]
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), (k, a[k], b[k])
    assert [r["loss"] for r in metrics(straight.run_dir)] == [r["loss"] for r in metrics(resumed.run_dir)]


class _Planted:
    def __reduce__(self):
        import pathlib

        return (pathlib.Path.touch, (pathlib.Path(_Planted.target),))


def test_resume_loads_a_checkpoint_as_data_only(tmp_path):
    """A pickle planted in checkpoint.pt never runs: --resume refuses it as bad input."""
    from e2eqp_cli.errors import SpecError

    res = run_training(load_spec(SPEC, ["train.iterations=1", "log.rollouts=0"]), tmp_path)
    _Planted.target = str(tmp_path / "pwned")
    torch.save({"model": _Planted()}, res.run_dir / "checkpoint.pt")
    with pytest.raises(SpecError, match="not a usable e2eqp checkpoint"):
        run_training(load_spec(SPEC, ["train.iterations=1", "log.rollouts=0"]), tmp_path, resume=res.run_dir)
    assert not (tmp_path / "pwned").exists()


def test_a_diverged_theta_is_a_skipped_step_and_then_training_diverged(tmp_path):
    """lr = 1e6 without clipping makes the MPC's H non-finite after one step: every later step is
    skipped ("non-finite QP data from θ", not an internal error) and the run ends with exit 1."""
    r = subprocess.run(
        [sys.executable, "-m", "e2eqp_cli", "train", str(ROOT / "tests" / "assets" / "di_mpc.yaml"), "--out", str(tmp_path),
         "-q", "--set", "train.lr=1e6", "--set", "train.iterations=15", "--set", "train.grad_clip=null"],
        capture_output=True, text=True, timeout=300)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "training diverged" in r.stderr and "internal error" not in r.stdout + r.stderr
    rows = [json.loads(line) for line in next((tmp_path / "di_mpc").iterdir()).joinpath("metrics.jsonl").read_text().splitlines()]
    skipped = [row for row in rows if "non-finite QP data from θ" in (row.get("skipped") or "")]
    assert len(skipped) >= 5 and all(row["loss"] is None for row in skipped)
