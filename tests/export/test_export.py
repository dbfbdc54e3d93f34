"""`e2eqp export`: every structure's exported policy against the torch policy (the reference),
the numpy reader of examples/, the compiled C library (float64 and float32) and ONNX."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from e2eqp_cli.cli import app
from e2eqp_cli.export import data
from e2eqp_cli.export.check import closed_loop, find_cc, observations, torch_actions
from e2eqp_cli.export.extract import extract, load_run

ROOT = Path(__file__).resolve().parents[2]
STRUCTURES = ["quadrotor", "lander", "projection", "mlp", "deepc", "linear_gain", "cvxpy"]


def reader():
    s = importlib.util.spec_from_file_location("read_policy", ROOT / "examples" / "read_policy.py")
    mod = importlib.util.module_from_spec(s)
    s.loader.exec_module(mod)
    return mod


def rel(u, ref):
    return float((np.abs(u - ref) / (1 + np.abs(ref))).max())


@pytest.mark.parametrize("name", STRUCTURES)
@pytest.mark.parametrize("fmt", ["json", "npz"])
def test_reader_reproduces_the_torch_policy(trained, tmp_path, name, fmt):
    exp, ck, rd = load_run(trained(name))
    ex = extract(exp, run_path=rd.path, checkpoint=ck)
    path = (data.write_json if fmt == "json" else data.write_npz)(ex, tmp_path / f"policy.{fmt}")
    obs = observations(exp, 120, seed=3)
    u_ref, st = torch_actions(exp.policy, obs)
    assert (st == 0).all()
    P = reader().Policy(path)
    U = np.stack([P(o) for o in obs])
    # DeePC's H (Hankel data, λ_g-regularized) has cond ≈ 1e6: both solvers are then good to ~1e-10
    # relative, so the comparison of two exact solutions is held to 1e-9 there (measured 1.6e-10)
    assert rel(U, u_ref) <= (1e-9 if name == "deepc" else 1e-10), rel(U, u_ref)
    # the observations exercise the inequalities: some QPs with active ones, some without
    if name in ("lander", "quadrotor", "projection", "deepc", "cvxpy"):
        with torch.no_grad():
            _, info = exp.policy.solve(torch.as_tensor(obs))
        frac = info.active.double().mean().item()
        assert 0 < frac < 1, frac


@pytest.mark.parametrize("name", ["quadrotor", "deepc"])
def test_reader_closed_loop_with_the_estimator(trained, tmp_path, name):
    exp, ck, rd = load_run(trained(name))
    path = data.write_json(extract(exp), tmp_path / "policy.json")
    Policy = reader().Policy

    class Ctrl:
        def __init__(self):
            self.p = Policy(path)

        def init(self, m):
            self.p.init(m)

        def step(self, m):
            return self.p.step(m), 0

        def policy(self, o):
            return self.p(o), 0

    r = closed_loop(exp, Ctrl, members=2, T=40)
    assert r["max_rel_dx"] <= 1e-9 and r["max_rel_du"] <= 1e-9, r


def test_numpy_dual_active_set_matches_clarabel():
    import cvxpy as cp

    rng = np.random.default_rng(0)
    for _ in range(20):
        n, m, p = 8, 12, 2
        A = rng.standard_normal((n, n))
        H = A @ A.T + 0.1 * np.eye(n)
        q, G, E = rng.standard_normal(n), rng.standard_normal((m, n)), rng.standard_normal((p, n))
        z0 = rng.standard_normal(n)
        h, b = G @ z0 + rng.uniform(0.0, 1.0, m) * (rng.random(m) < 0.7), E @ z0  # z0 feasible; ~30% tight
        z, status, _ = data.dual_active_set(H, q, G, h, E, b)
        x = cp.Variable(n)
        cp.Problem(cp.Minimize(0.5 * cp.quad_form(x, H) + q @ x), [G @ x <= h, E @ x == b]).solve(
            solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
        assert status == 0 and np.abs(z - x.value).max() < 1e-7, np.abs(z - x.value).max()
        zr = reader().qp(H, q, G, h, E, b)
        assert np.abs(zr - z).max() < 1e-10


needs_cc = pytest.mark.skipif(find_cc() is None, reason="no C compiler (cc, gcc or clang) on PATH: the C export cannot be built")


@needs_cc
@pytest.mark.parametrize("name", ["quadrotor", "lander", "projection", "deepc", "cvxpy"])
def test_c_export_reproduces_torch(trained, tmp_path, name):
    from e2eqp_cli.export import export_run

    rep = export_run(trained(name), "c", tmp_path / "c", n_check=400, closed_loop_members=2)
    f64, f32 = rep["c_float64"], rep["c_float32"]
    assert f64["max_rel_du"] <= 1e-8, f64
    assert f64["status_counts"] == {"0": 400}
    assert f64["closed_loop"]["max_rel_dx"] <= 1e-6 and f64["closed_loop"]["export_nonzero_status"] == 0
    assert f32["max_rel_du"] <= 1e-2  # float32: reported, loosely bounded
    assert f64["us_per_call"]["median"] > 0
    written = json.loads((tmp_path / "c" / "check.json").read_text())
    assert written["c_float64"]["max_abs_du"] == f64["max_abs_du"]
    hdr = (tmp_path / "c" / "e2eqp_policy.h").read_text()
    assert "E2EQP_MAX_ITERATIONS" in hdr and "malloc" not in (tmp_path / "c" / "e2eqp_policy.c").read_text()


@needs_cc
def test_c_library_reports_bad_input_and_falls_back(trained, tmp_path):
    from e2eqp_cli.export import export_run
    from e2eqp_cli.export.check import CController, compile_c

    export_run(trained("lander"), "c", tmp_path, check=False, prefix="lander_ctl")  # a custom prefix
    assert (tmp_path / "lander_ctl_policy.h").exists()
    exp, _, _ = load_run(trained("lander"))
    b = compile_c(tmp_path, "lander_ctl", False)
    c = CController(b["so"], "lander_ctl", exp.plant.nu, exp.plant.nx, exp.policy.n_obs, False)
    obs = np.zeros(exp.policy.n_obs)
    obs[1] = np.nan
    u, st = c.policy(obs)
    assert st == 3
    np.testing.assert_allclose(u, exp.policy.fallback_input(1)[0].numpy(), rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ["projection", "mlp"])
def test_onnx_matches_torch(trained, tmp_path, name):
    pytest.importorskip("onnxruntime", reason="onnxruntime is in the `export` and `dev` extras")
    from e2eqp_cli.export import export_run

    rep = export_run(trained(name), "onnx", tmp_path, n_check=500, closed_loop_members=2)
    assert rep["onnxruntime_vs_torch"]["max_abs_du"] <= 1e-9
    assert rep["closed_loop"]["along_torch_trajectory"]["max_abs_du"] <= 1e-9


def test_cli_export_and_its_errors(trained, tmp_path):
    r = CliRunner().invoke(app, ["export", str(trained("linear_gain")), "--to", "json", "--out", str(tmp_path / "j"),
                                 "--check-obs", "50"])
    assert r.exit_code == 0, r.output
    rep = json.loads((tmp_path / "j" / "check.json").read_text())
    assert rep["numpy_vs_torch"]["max_rel_du"] <= 1e-12
    for args, msg in ((["--to", "xml"], "allowed: json, npz, c, onnx"), (["--to", "onnx"], "only the projection and mlp")):
        r = CliRunner().invoke(app, ["export", str(trained("lander")), *args, "--out", str(tmp_path / "x")])
        assert r.exit_code == 2 and msg in r.output, r.output
    r = CliRunner().invoke(app, ["export", str(tmp_path), "--to", "c", "--out", str(tmp_path / "y")])
    assert r.exit_code == 2 and "not a run directory" in r.output


def test_extracted_maps_rebuild_the_torch_qp(trained):
    """q, h, b from the exported affine maps equal the policy's own build() at random observations."""
    exp, _, _ = load_run(trained("quadrotor"))
    a = extract(exp)["arrays"]
    obs = torch.randn(16, exp.policy.n_obs, dtype=torch.float64)
    d = exp.policy.build(obs)
    np.testing.assert_allclose(a["q0"] + obs.numpy() @ a["Fq"].T, d.q.detach().numpy(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(a["H"], d.H.detach().numpy(), rtol=0, atol=1e-12 * np.abs(a["H"]).max())
