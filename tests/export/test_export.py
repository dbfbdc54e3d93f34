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
    # DeePC's H (Hankel data, λ_g-regularized) has cond ≈ 1e6; with solve_qp's refinement step
    # (qp/_refine.py) torch meets 1e-10 on this run (test_deepc_reader_is_exact holds the reader to
    # 1e-10 of a 40-digit solution independently of torch).
    assert rel(U, u_ref) <= 1e-10, rel(U, u_ref)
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


def _exact_u(a, phi, act):
    """u at the exact (40-digit) KKT point of the QP as trained (H, G, E; not the solve form) with the
    inequalities `act` held as equalities; also the multipliers of `act` and the slacks G z − h."""
    import mpmath as mp

    mp.mp.dps = 40
    f = lambda x: mp.matrix(np.asarray(x, float).tolist())  # exact: every float64 is a 40-digit number
    H, n = f(a["H"]), a["H"].shape[0]
    rows = [a["E"]] if "E" in a else []
    rhs = [f(a["b0"]) + f(a["Fb"]) * f(phi)] if "E" in a else []
    h = f(a["h0"]) + f(a["Fh"]) * f(phi) if "G" in a else None
    if act:
        rows.append(a["G"][act])
        rhs.append(mp.matrix([h[i] for i in act]))
    N = np.vstack(rows) if rows else np.zeros((0, n))
    k = N.shape[0]
    K = mp.zeros(n + k, n + k)
    K[:n, :n] = H
    if k:
        K[n:, :n], K[:n, n:] = f(N), f(N.T)
    r = mp.matrix(n + k, 1)
    r[:n, 0] = -(f(a["q0"]) + f(a["Fq"]) * f(phi))
    for i, v in enumerate([x for blk in rhs for x in blk]):
        r[n + i] = v
    s = mp.lu_solve(K, r)
    z = s[:n, 0]
    d = f(a["d"]) + (f(a["Fd"]) * f(phi) if "Fd" in a else 0)
    u = f(a["C"]) * z + d
    lam = [float(s[n + k - len(act) + i]) for i in range(len(act))]
    slack = [float(v) for v in (f(a["G"]) * z - h)] if "G" in a else []
    return np.array([float(v) for v in u]), lam, slack


def test_deepc_reader_is_exact(trained, tmp_path):
    """The reader against an independent exact reference: the 40-digit KKT solution (mpmath) of the
    QP as trained, on the reader's final active set, certified optimal (multipliers ≥ 0, the other
    inequalities satisfied). DeePC is the ill-conditioned structure (cond H ≈ 1e6)."""
    exp, ck, rd = load_run(trained("deepc"))
    ex = extract(exp)
    a = ex["arrays"]
    path = data.write_json(ex, tmp_path / "policy.json")
    obs = observations(exp, 120, seed=3)
    u_ref, _ = torch_actions(exp.policy, obs)
    R = reader()
    P = R.Policy(path)
    U = np.stack([P(o) for o in obs])
    c_all = [a["c0"] + a["Fc"] @ o[ex["meta"]["features"]["index"]] for o in obs]  # deepc: identity features
    w_all = [R.project(a["w0"] + a["Fw"] @ o, a["M"], c) for o, c in zip(obs, c_all)]
    active = [[j for j in range(c.shape[0]) if a["M"][j] @ w - c[j] > -1e-9 * (1 + abs(c[j]))] for w, c in zip(w_all, c_all)]
    gap = (np.abs(U - u_ref) / (1 + np.abs(u_ref))).max(1)
    with_bound = [i for i in range(len(obs)) if active[i]]
    assert with_bound and len(with_bound) < len(obs)  # some observations hit the input bounds, some do not
    worst = {*np.argsort(gap)[-2:].tolist(), max(with_bound, key=lambda i: gap[i])}  # + the worst with a bound active
    n_act = []
    for i in worst:
        ue, lam, slack = _exact_u(a, obs[i], active[i])
        assert min(lam, default=0) >= -1e-12 and max(slack, default=0) <= 1e-12, (lam, slack)
        assert rel(U[i], ue) <= 1e-10, (rel(U[i], ue), rel(u_ref[i], ue))
        n_act.append(len(active[i]))
    assert max(n_act) > 0  # an observation with an active input bound among those checked


def test_reader_and_numpy_solvers_match_clarabel():
    """The reader's projection (on the exporter's solve form) and `dual_active_set` (on the QP as
    given) against Clarabel at tight tolerances, on random QPs with equalities and inequalities."""
    import cvxpy as cp

    from e2eqp_cli.export.extract import solve_form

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
        # the solve form with the readout u = z (C = I): z = R w + r0 at φ = 0
        zero = lambda k: np.zeros((k, 1))  # noqa: E731
        sf = solve_form({"H": H, "q0": q, "Fq": zero(n), "G": G, "h0": h, "Fh": zero(m), "E": E, "b0": b,
                         "Fb": zero(p)}, {"C": np.eye(n), "d": np.zeros(n)})
        zr = sf["R"] @ reader().project(sf["w0"], sf["M"], sf["c0"]) + sf["r0"]
        assert np.abs(zr - x.value).max() < 1e-7 and np.abs(zr - z).max() < 1e-10, np.abs(zr - z).max()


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


@needs_cc
def test_c_library_is_reentrant(trained, tmp_path):
    """Two controllers (two workspaces) on one library, fed different measurement streams, give the
    same inputs interleaved step by step, and run at once in two threads, as each run alone."""
    import threading

    from e2eqp_cli.export import export_run
    from e2eqp_cli.export.check import CController, compile_c

    run = trained("quadrotor")  # MPC + Luenberger: the estimator's state lives in the workspace too
    export_run(run, "c", tmp_path, check=False)
    exp, _, _ = load_run(run)
    so = compile_c(tmp_path, "e2eqp", False)["so"]
    ny, T = exp.estimator.C.shape[0], 1500
    rng = np.random.default_rng(0)
    streams = [rng.standard_normal((T, ny)) * s for s in (0.3, 2.0)]  # the second drives the bounds active

    def make():
        return CController(so, "e2eqp", exp.plant.nu, ny, exp.policy.n_obs, False)

    def alone(y):
        c = make()
        c.init(y[0])
        return np.array([c.step(m)[0] for m in y])

    ref = [alone(y) for y in streams]
    assert np.abs(ref[0] - ref[1]).max() > 1e-3  # the two streams really differ
    a, b = make(), make()
    a.init(streams[0][0])
    b.init(streams[1][0])
    inter = [[], []]
    for t in range(T):
        inter[0].append(a.step(streams[0][t])[0])
        inter[1].append(b.step(streams[1][t])[0])
    for k in range(2):
        np.testing.assert_array_equal(np.array(inter[k]), ref[k])
    out = [None, None]

    def work(k):
        out[k] = alone(streams[k])

    threads = [threading.Thread(target=work, args=(k,)) for k in range(2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    for k in range(2):
        np.testing.assert_array_equal(out[k], ref[k])
