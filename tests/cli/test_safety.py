"""Runs are safe and self-contained; I/O and environment errors are one line with exit 2 or 1."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from cli_helpers import MPC, ROOT, SPEC, invoke

from e2eqp_cli.logs.mcap import read_mcap


def _cli(*args, env=None, timeout=60, cwd=None):
    e = {**os.environ, **(env or {})}
    return subprocess.run([sys.executable, "-m", "e2eqp_cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=e, cwd=cwd or ROOT)


def _one_line_error(r, code):
    assert r.returncode == code, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr and "internal error" not in r.stderr
    assert r.stderr.strip() and len(r.stderr.strip().splitlines()) <= 3, r.stderr


class _Planted:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (Path(self.marker),))


def test_a_planted_pickle_in_checkpoint_pt_never_runs(run_copy, tmp_path):
    marker = tmp_path / "pwned"
    with open(run_copy / "checkpoint.pt", "wb") as fh:
        pickle.dump({"model": _Planted(marker)}, fh)
    r = _cli("eval", run_copy, "--fleet", "4")  # the CLI process itself
    _one_line_error(r, 2)
    assert "not a usable e2eqp checkpoint" in r.stderr
    for args in (["report", run_copy], ["show", run_copy], ["train", "--resume", run_copy, "-q"]):
        res = invoke(*args)
        assert res.exit_code == 2, (args, res.output)
    assert not marker.exists()


@pytest.mark.parametrize("name", ["..", ".", ".hidden"])
def test_a_run_name_never_leaves_out(tmp_path, name):
    spec = tmp_path / "s.yaml"
    spec.write_text(SPEC.read_text().replace("name: di_projection", f"name: '{name}'"))
    out = tmp_path / "deep" / "out"
    for args in (["train", spec, "--out", out, "-q", "--set", "train.iterations=1"], ["validate", spec],
                 ["eval", spec, "--out", out, "--fleet", "2"]):
        res = invoke(*args)
        assert res.exit_code == 2, res.output
        assert "name (line 1)" in res.output and "s.yaml" in res.output
    assert not any(p for p in tmp_path.rglob("*") if p.name not in ("s.yaml",) and p.is_file())


PROBLEM = textwrap.dedent('''
    import cvxpy as cp
    import numpy as np


    def make():
        x = cp.Parameter(2, name="x")
        r = cp.Parameter(1, name="r", value=np.array([1.0]))
        u = cp.Variable(1, name="u")
        xn = cp.Variable(2)
        A = np.array([[1.0, 0.1], [0.0, 1.0]])
        B = np.array([[0.005], [0.1]])
        prob = cp.Problem(cp.Minimize(cp.sum_squares(xn) + cp.sum_squares(cp.multiply(r, u))),
                          [xn == A @ x + B @ u, u <= 1, u >= -1])
        return prob, {"x": x, "r": r}, u
''')

CVX_SPEC = textwrap.dedent('''
    name: di_cvx
    seed: 0
    plant: {kind: double_integrator, params: {dt: 0.1}}
    initial_state:
      states: {position: {uniform: [-1, 1]}}
    policy: {structure: cvxpy, problem: "PROBLEM:make", theta: [r], observation: [x]}
    objective: {horizon: 10, loss: {kind: quadratic, Q: 1.0, R: 0.1}}
    train: {iterations: 2, rollouts: 8, lr: 0.05}
    log: {rollouts: 1, every: 1}
    eval: {fleet: 8}
''')


def test_cvxpy_run_is_self_contained_and_user_code_stays_in_the_spec_folder(tmp_path):
    proj = tmp_path / "proj"
    (proj / "problems").mkdir(parents=True)
    (proj / "problems" / "p.py").write_text(PROBLEM)
    spec = proj / "cvx.yaml"
    spec.write_text(CVX_SPEC.replace("PROBLEM", "problems/p.py"))
    out = tmp_path / "runs"
    res = invoke("train", spec, "--out", out, "-q")
    assert res.exit_code == 0, res.output
    run = next((out / "di_cvx").iterdir())
    import hashlib

    rec = json.loads((run / "run.json").read_text())
    copy = run / "problems" / "p.py"
    assert copy.read_text() == PROBLEM
    assert rec["user_code"]["sha256"] == hashlib.sha256(PROBLEM.encode()).hexdigest()
    assert rec["command"] and rec["spec_path"] == str(spec.resolve())  # the argv itself: test_progress
    assert rec["e2eqp_version"] and "git_commit" in rec
    shutil.rmtree(proj)  # the run directory alone evaluates and reports
    res = invoke("eval", run, "--fleet", "8")
    assert res.exit_code == 0, res.output
    assert f"executes user code {copy}" in res.output.replace("\n", "")
    res = invoke("report", run)
    assert res.exit_code == 0 and "executes user code" in res.output, res.output
    copy.write_text(PROBLEM + "\nimport os\n")  # a changed copy is refused, not executed
    res = invoke("eval", run, "--fleet", "8")
    assert res.exit_code == 2 and "changed since training" in res.output

    # a problem file outside the spec's folder runs only with --trust-code
    (tmp_path / "outside.py").write_text(PROBLEM)
    inner = tmp_path / "inner"
    inner.mkdir()
    spec2 = inner / "cvx.yaml"
    spec2.write_text(CVX_SPEC.replace("PROBLEM", "../outside.py"))
    for cmd in (["validate", spec2], ["show", spec2], ["train", spec2, "--out", out, "-q"], ["eval", spec2, "--out", out]):
        res = invoke(*cmd)
        assert res.exit_code == 2, (cmd, res.output)
        assert "--trust-code" in res.output and "policy.problem (line 7)" in res.output
    res = invoke("validate", spec2, "--trust-code")
    assert res.exit_code == 0, res.output


def test_eval_mcap_has_the_metadata_of_rollouts_mcap(run_copy):
    res = invoke("eval", run_copy, "--fleet", "4")
    assert res.exit_code == 0, res.output
    train_meta = read_mcap(run_copy / "rollouts.mcap")["metadata"]["e2eqp"]
    eval_meta = read_mcap(next(run_copy.glob("eval-trained-*.mcap")))["metadata"]["e2eqp"]
    assert set(train_meta) <= set(eval_meta)
    for k in ("spec", "version.torch", "command", "e2eqp_version", "git_commit"):
        assert k in eval_meta


def _strict(text):
    def bad(c):
        raise ValueError(f"non-strict JSON token {c}")

    return json.loads(text, parse_constant=bad)


def test_metrics_and_eval_json_are_strict_json(tmp_path, monkeypatch):
    from e2eqp_cli import rollout as ro

    real = ro.Loss.__call__
    calls = {"n": 0}

    def nan_once(self, traj):  # the first iteration's loss is NaN (a skipped step), then normal
        J = real(self, traj)
        if not traj.x.requires_grad:  # validate's build check scores a trajectory of zeros first
            return J
        calls["n"] += 1
        return J * float("nan") if calls["n"] == 1 else J

    monkeypatch.setattr(ro.Loss, "__call__", nan_once)
    res = invoke("train", SPEC, "--out", tmp_path, "-q", "--set", "train.iterations=3")
    assert res.exit_code == 0, res.output
    run = next((tmp_path / "di_projection").iterdir())
    rows = [_strict(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    assert rows[0]["loss"] is None and rows[0]["skipped"] == "non-finite loss"
    monkeypatch.setattr(ro.Loss, "__call__", lambda self, traj: real(self, traj) * float("nan"))
    res = invoke("eval", run, "--fleet", "4")
    assert res.exit_code == 0, res.output
    ev = _strict(next(run.glob("eval-*.json")).read_text())
    assert ev["metrics"]["J"]["mean"] is None and ev["metrics"]["J"]["n_nonfinite"] == 4


def test_a_run_whose_every_step_was_skipped_exits_1(tmp_path, monkeypatch):
    from e2eqp_cli import rollout as ro

    monkeypatch.setattr(ro.Loss, "__call__", lambda self, traj: traj.x[-1, :, 0] * float("nan"))
    res = invoke("train", SPEC, "--out", tmp_path, "-q", "--set", "train.iterations=3")
    assert res.exit_code == 1
    assert "training diverged" in res.output and "final loss nan" not in res.output


# ---------------------------------------------------------------------- I/O and environment
def test_out_that_cannot_be_created(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    r = _cli("train", SPEC, "--out", blocker / "runs", "-q", "--set", "train.iterations=1")
    _one_line_error(r, 2)
    assert "--out" in r.stderr


def test_a_full_disk_is_one_line_exit_1(tmp_path, monkeypatch):
    import errno

    import e2eqp_cli.runs as runs

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "x"))

    monkeypatch.setattr(runs, "atomic_torch_save", full)
    monkeypatch.setattr("e2eqp_cli.train.atomic_torch_save", full)
    res = invoke("train", SPEC, "--out", tmp_path, "-q", "--set", "train.iterations=2")
    assert res.exit_code == 1, res.output
    assert "No space left on device" in res.output and "internal error" not in res.output


@pytest.mark.parametrize("content", [b"not a checkpoint at all", "truncated"])
def test_foreign_or_truncated_checkpoint(run_copy, content):
    ck = run_copy / "checkpoint.pt"
    data = ck.read_bytes()
    ck.write_bytes(data[: len(data) // 2] if content == "truncated" else content)
    r = _cli("eval", run_copy, "--fleet", "4")
    _one_line_error(r, 2)
    assert "checkpoint" in r.stderr


def test_truncated_or_foreign_mcap_on_resume(run_copy):
    m = run_copy / "rollouts.mcap"
    m.write_bytes(m.read_bytes()[:200])
    res = invoke("train", "--resume", run_copy, "-q")
    assert res.exit_code == 2 and "rollouts.mcap" in res.output and "Traceback" not in res.output


def test_non_utf8_spec(tmp_path):
    p = tmp_path / "latin1.yaml"
    p.write_bytes(SPEC.read_bytes().replace(b"name: di_projection", b"name: di_projection\ndescription: caf\xe9"))
    r = _cli("validate", p)
    _one_line_error(r, 2)
    assert "not UTF-8" in r.stderr and "line 2" in r.stderr


def test_threads_env_var_that_is_not_a_number():
    r = _cli("train", SPEC, "-q", env={"E2EQP_THREADS": "abc"})
    _one_line_error(r, 2)
    assert "E2EQP_THREADS='abc'" in r.stderr


def test_fifo_and_dev_zero_as_the_spec(tmp_path):
    fifo = tmp_path / "spec.yaml"
    os.mkfifo(fifo)
    # the process itself (a read would block or never end); the other commands: the corpus
    for cmd, target in (("validate", fifo), ("train", Path("/dev/zero"))):
        r = _cli(cmd, target, timeout=30)
        _one_line_error(r, 2)
        assert "not a regular file" in r.stderr, (cmd, target, r.stderr)
    for cmd in ("eval", "show"):
        res = invoke(cmd, fifo)
        assert res.exit_code == 2 and "not a regular file" in res.output, res.output


def test_diverging_qp_training_is_masked_and_reported(tmp_path):
    # finite for the plant alone (validate's check), but the closed loop's cost and QP overflow
    init = "initial_state={states: {position: {choice: [0.5, 1.0e+200]}, velocity: {choice: [0.1, 1.0e+200]}}}"
    res = invoke("train", MPC, "--out", tmp_path, "-q", "--set", "train.iterations=2", "--set", init,
                 "--set", "train.max_qp_failures=0.9")
    assert res.exit_code == 0, res.output
    rows = [json.loads(l) for l in next((tmp_path / "di_mpc").iterdir()).joinpath("metrics.jsonl").read_text().splitlines()]
    assert all(0 < r["failed_rollouts"] < 64 for r in rows if "iteration" in r)
