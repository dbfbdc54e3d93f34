"""`e2eqp show`: on a run directory the learned parameters in readable form; piped, valid YAML."""

from __future__ import annotations

import re
import subprocess
import sys

import numpy as np
import torch
import yaml
from cli_helpers import MPC, ROOT, SPEC, invoke

from e2eqp_cli.runs import load_checkpoint


def _numbers(s: str) -> np.ndarray:
    return np.array([float(v) for v in re.findall(r"[-+]?\d+\.?\d*(?:e[-+]?\d+)?", s)])


def test_show_run_prints_q_r_p_and_the_riccati_gain_of_the_unconstrained_mpc(tmp_path):
    res = invoke("train", MPC, "--out", tmp_path, "-q", "--set", "train.iterations=3")
    assert res.exit_code == 0, res.output
    run = next((tmp_path / "di_mpc").iterdir())
    res = invoke("show", run)
    assert res.exit_code == 0, res.output
    text = res.output
    assert f"run {run}" in text.replace("\n", "") and "checkpoint at iteration 3" in text
    line = {k: next(l for l in text.splitlines() if l.lstrip("# ").startswith(f"{k} = ")) for k in ("Q", "R", "P")}
    Q, R, P = (np.diag(_numbers(line[k].split("=", 1)[1])) for k in ("Q", "R", "P"))
    # the learned weights moved away from the spec's initial ones
    assert not np.allclose(np.diag(Q), [0.1, 0.1], rtol=1e-3)
    # independent reference: the N-step Riccati recursion on the MPC's model with the printed
    # weights gives the gain of the unconstrained MPC, which |u| <= 1 leaves untouched near x = 0
    from e2eqp_cli.assemble import build_experiment
    from e2eqp_cli.config import load_spec

    pol = build_experiment(load_spec(run / "resolved.yaml")).policy
    A, B = pol.A.detach().numpy(), pol.B.detach().numpy()
    S = P.copy()
    for _ in range(pol.N):
        K = np.linalg.solve(R + B.T @ S @ B, B.T @ S @ A)
        S = Q + A.T @ S @ (A - B @ K)
    kline = next(l for l in text.splitlines() if "equivalent linear gain" in l)
    K_show = _numbers(kline.split("K =", 1)[1])
    assert np.allclose(K_show, K.ravel(), rtol=1e-4, atol=1e-7), (K_show, K)
    ck = load_checkpoint(run / "checkpoint.pt")
    assert "policy" in ck["model"]


def test_show_run_of_a_network_gives_weight_shapes(trained_run):
    res = invoke("show", trained_run)
    assert res.exit_code == 0, res.output
    assert "policy.W1: shape (8, 2)" in res.output and "policy.W2: shape (1, 8)" in res.output
    W1 = load_checkpoint(trained_run / "checkpoint.pt")["model"]["policy"]["W1"]
    printed = _numbers(next(l for l in res.output.splitlines() if "policy.W1" in l).split("=", 1)[1])
    assert np.allclose(printed, W1.reshape(-1).numpy(), rtol=1e-5, atol=1e-6)
    assert torch.is_tensor(W1)


def test_show_piped_to_a_file_is_valid_yaml(tmp_path):
    f = tmp_path / "f.yaml"
    with open(f, "w") as fh:
        r = subprocess.run([sys.executable, "-m", "e2eqp_cli", "show", str(SPEC)], stdout=fh, stderr=subprocess.PIPE,
                           text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    back = yaml.safe_load(f.read_text())
    from e2eqp_cli.config import load_spec, resolved_yaml

    assert back == yaml.safe_load(resolved_yaml(load_spec(SPEC).spec))
    assert "projection" in f.read_text()  # the QP description is there, as comments
