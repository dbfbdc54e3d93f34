"""A trained experiment -> the policy as plain data (numpy arrays and metadata).

The exported controller, format `e2eqp-policy` version 1 (every array float64, row-major):

    φ      = features(obs)               φ_i = obs[idx_i], sin(obs[idx_i]) or cos(obs[idx_i])
    q      = q0 + Fq φ,  h = h0 + Fh φ,  b = b0 + Fb φ
    z*     = argmin ½ zᵀ H z + qᵀ z   s.t.  G z ≤ h,  E z = b          (H, G, E fixed: θ folded in)
    u      = clip(C z* + d + Fd φ, lo, hi)   (±inf: no bound; Fd only where equalities were eliminated)
    u_fallback: the input applied when the QP fails (the torch rollout's: the readout of z = 0)

and, when the run has an estimator, the map from the measurement to `obs`:

    none        obs = the plant state x (the measurement is x)
    luenberger  ξ₀ = K0 (y₀ − y_op);  obs_t = ξ_t;  ξ_{t+1} = A ξ_t + B (u_t − u_op) + L (y_t − y_op − C ξ_t)
    history     obs_t = [u_{t−T}, …, u_{t−1}, y_{t−T+1}, …, y_t] (u before the first step: u_init,
                y before the first measurement: y₀)

The solve form, the same policy after a change of variables (what `examples/read_policy.py`
evaluates; the exporter eliminates the equalities, z = N x + z_p(φ) with N an orthonormal basis of
null(E), and whitens the reduced Hessian, x = L⁻ᵀ w with NᵀHN = LLᵀ, so that the QP becomes the
projection of a point onto a polyhedron; rows of M are scaled to unit norm):

    w*     = argmin |w − (w0 + Fw φ)|²   s.t.  M w ≤ c0 + Fc φ
    u      = clip(R w* + r0 + Fr φ, lo, hi)

and the estimator as one linear system from the measurement y (the state s has size 0 when the
run has none; then obs = y):

    s₀ = S0 y₀ + s0;   each step: obs_t = Os s_t + Oy y_t,   s_{t+1} = As s_t + Ay y_t + Au u_t + a

The affine maps are read off the policy's public `build(obs)` at obs = 0 and the unit vectors
(every QP structure's q, h, b are affine in its parameter vector; the projection/mlp QP's in the
features φ), then checked on random observations; a map that is not affine, or an H, G, E that
depends on the observation, is refused with a clear error.
"""

from __future__ import annotations

import datetime as _dt
import math
from pathlib import Path

import numpy as np
import torch

from e2eqp_cli.errors import SpecError
from e2eqp_cli.export.forms import estimator_form, solve_form

FORMAT = "e2eqp-policy"
VERSION = 2  # 2: the solve form (w0 … Fr) and the linear estimator (S0 … a) added


def _np(t) -> np.ndarray:
    return np.array(t.detach().cpu().double().numpy(), dtype=np.float64)


def load_run(run: Path):
    """(experiment, checkpoint dict, run dir) of a run directory with a checkpoint."""
    from e2eqp_cli.assemble import build_experiment
    from e2eqp_cli.config import load_spec
    from e2eqp_cli.runs import RunDir

    run = Path(run)
    if not run.is_dir() or not (run / "resolved.yaml").exists():
        raise SpecError(f"{run}: not a run directory (no resolved.yaml); give the directory `e2eqp train` wrote")
    rd = RunDir(run)
    if not rd.checkpoint.exists():
        raise SpecError(f"{run}: the run has no checkpoint.pt yet; export needs a trained policy")
    from e2eqp_cli.runs import run_user_code

    run_user_code(rd)  # a cvxpy run executes its own copy of the problem file: refused if it changed since training
    ls = load_spec(rd.resolved)
    exp = build_experiment(ls)
    from e2eqp_cli.runs import load_checkpoint

    ck = load_checkpoint(rd.checkpoint)  # weights_only: a planted pickle cannot run
    exp.load_state_dict(ck["model"])
    return exp, ck, rd


# ------------------------------------------------------------------------------ features
def feature_map(policy) -> dict:
    """kinds ('id' | 'sin' | 'cos') and indices into obs; identity over n_obs for structures
    without a feature map."""
    fm = getattr(policy, "features", None)
    if fm is None or policy.structure not in ("projection", "mlp"):
        n = int(policy.n_obs)
        return {"kind": ["id"] * n, "index": list(range(n)), "names": None}
    idx = [int(i) for i in fm.idx.tolist()]
    kinds = ["sin" if s else ("cos" if c else "id") for s, c in zip(fm.is_sin.tolist(), fm.is_cos.tolist())]
    return {"kind": kinds, "index": idx, "names": list(fm.names)}


# ------------------------------------------------------------------------------ QP maps
def _affine(name: str, batch: torch.Tensor | None, M: int, dim: int):
    """(v0 (k,), F (k, nφ)) from the values of a map at φ = 0 (row 0) and φ = e_i (row i + 1)."""
    if batch is None:
        return None, None
    t = batch.detach()
    if t.dim() == 1:
        v0 = _np(t)
        return v0, np.zeros((v0.shape[0], dim))
    v = _np(t)
    if v.shape[0] != M:
        raise SpecError(f"export: the policy's {name} has batch size {v.shape[0]}, expected {M}")
    return v[0].copy(), (v[1:] - v[0]).T.copy()


def _fixed(name: str, mat: torch.Tensor | None):
    if mat is None:
        return None
    t = mat.detach()
    if t.dim() == 2:
        return _np(t)
    v = _np(t)
    if np.abs(v - v[:1]).max() > 1e-13 * (1 + np.abs(v).max()):
        raise SpecError(
            f"export: the policy's {name} depends on the observation; the exported QP needs a fixed {name} "
            "(only q, h, b may depend on the observation)"
        )
    return v[0].copy()


def qp_maps(policy, dtype=torch.float64, seed: int = 0) -> dict:
    """The fixed QP matrices and the affine maps φ -> q, h, b of a QP policy."""
    s = policy.structure
    if s in ("projection", "mlp"):  # the projection QP (mlp: the same network, relu = this QP)
        W1, b1 = _np(policy.W1), _np(policy.b1)
        h_ = W1.shape[0]
        nphi = W1.shape[1]
        return {"H": np.eye(h_), "q0": -b1, "Fq": -W1, "G": -np.eye(h_), "h0": np.zeros(h_),
                "Fh": np.zeros((h_, nphi)), "E": None, "b0": None, "Fb": None}
    if not hasattr(policy, "build"):
        raise SpecError(f"export: the `{s}` policy has no QP (no build method); nothing to export")
    n_obs = int(policy.n_obs)
    probe = torch.cat([torch.zeros(1, n_obs, dtype=dtype), torch.eye(n_obs, dtype=dtype)])
    M = n_obs + 1
    with torch.no_grad():
        d = policy.build(probe)
    out = {"H": _fixed("H", d.H), "G": _fixed("G", d.G), "E": _fixed("E", d.E)}
    out["H"] = 0.5 * (out["H"] + out["H"].T)
    for k, v in (("q", d.q), ("h", d.h), ("b", d.b)):
        out[f"{k}0"], out[f"F{k}"] = _affine(k, v, M, n_obs)
    # the maps must be affine: check them at random observations (several scales)
    g = torch.Generator().manual_seed(seed)
    R = torch.randn(8, n_obs, generator=g, dtype=dtype) * torch.logspace(-1, 1, 8, dtype=dtype)[:, None]
    with torch.no_grad():
        dr = policy.build(R)
    Rn = _np(R)
    for k, v in (("q", dr.q), ("h", dr.h), ("b", dr.b)):
        if v is None:
            continue
        got = out[f"{k}0"][None] + Rn @ out[f"F{k}"].T
        ref = _np(v) if v.dim() == 2 else np.broadcast_to(_np(v), got.shape)
        if np.abs(got - ref).max() > 1e-9 * (1 + np.abs(ref).max()):
            raise SpecError(f"export: the policy's {k} is not affine in the observation; it cannot be exported as a fixed QP")
    return out


def readout_map(policy, nz: int, dtype=torch.float64) -> dict:
    """u = clip(C z + d, lo, hi) of a QP policy."""
    s = policy.structure
    nu = int(policy.nu)
    inf = np.full(nu, math.inf)
    if s in ("projection", "mlp"):
        sc = float(policy.output_scale)
        lo, hi = (-inf, inf)
        if policy.bounds:
            lo, hi = _np(policy.u_lo), _np(policy.u_hi)
        return {"C": sc * _np(policy.W2), "d": sc * _np(policy.b2), "lo": lo, "hi": hi}
    if s == "mpc":
        C = np.zeros((nu, nz))
        C[:, :nu] = np.eye(nu)
        return {"C": C, "d": _np(policy.u_op), "lo": _np(policy.u_lo), "hi": _np(policy.u_hi)}
    if s == "deepc":
        return {"C": _np(policy.Uf[:nu]), "d": np.zeros(nu), "lo": -inf, "hi": inf}
    if s == "linear_gain":
        return {"C": np.eye(nu), "d": _np(policy.u_op), "lo": -inf, "hi": inf}
    # any other structure: the readout must be affine; probe it at 0 and the unit vectors
    Z = torch.cat([torch.zeros(1, nz, dtype=dtype), torch.eye(nz, dtype=dtype)])
    with torch.no_grad():
        U = _np(policy.readout(Z))
    d = U[0].copy()
    C = (U[1:] - d).T.copy()
    g = torch.Generator().manual_seed(1)
    R = torch.randn(4, nz, generator=g, dtype=dtype)
    with torch.no_grad():
        ref = _np(policy.readout(R))
    if np.abs(d + _np(R) @ C.T - ref).max() > 1e-9 * (1 + np.abs(ref).max()):
        raise SpecError(f"export: the `{s}` policy's readout is not affine in z; it cannot be exported")
    return {"C": C, "d": d, "lo": -inf, "hi": inf}


# ------------------------------------------------------------------------------ estimator
def estimator_map(exp) -> dict:
    est = exp.estimator
    kind = getattr(est, "kind", "none")
    if kind == "none":
        return {"kind": "none", "n_meas": int(exp.plant.nx)}
    if kind == "luenberger":
        A, B, C, E = _np(est.A), _np(est.B), _np(est.C), _np(est.E)
        n, nc, ny, nu = A.shape[0], E.shape[1], C.shape[0], B.shape[1]
        Aa = np.block([[A, E], [np.zeros((nc, n)), np.eye(nc)]])
        Ba = np.vstack([B, np.zeros((nc, nu))])
        La = np.vstack([_np(est.L_x), _np(est.L_c)])
        Ca = np.hstack([C, np.zeros((ny, nc))])
        K0 = np.vstack([np.linalg.pinv(C), np.zeros((nc, ny))])
        # the torch estimator's init uses torch.linalg.pinv; use its value so that ξ₀ agrees bit for bit
        with torch.no_grad():
            K0[:n] = _np(torch.linalg.pinv(est.C))
        return {"kind": "luenberger", "n_meas": ny, "n_state": n + nc, "A": Aa, "B": Ba, "L": La, "C": Ca,
                "K0": K0, "u_op": _np(est.u_op), "y_op": _np(est.y_op)}
    if kind == "history":
        nu = int(exp.plant.nu)
        return {"kind": "history", "n_meas": int(exp.plant.ny), "T_ini": int(est.T_ini), "nu": nu,
                "ny": int(exp.plant.ny), "u_init": _np(est.u_init)}
    raise SpecError(f"export: estimator kind `{kind}` is not supported (none, luenberger, history)")


# ------------------------------------------------------------------------------ all of it
def extract(exp, *, run_path: Path | None = None, checkpoint: dict | None = None) -> dict:
    """The policy (and estimator) of an experiment as a plain dict: numpy arrays + metadata."""
    from e2eqp_cli import __version__
    from e2eqp_cli.config import resolved_yaml

    policy, plant = exp.policy, exp.plant
    s = policy.structure
    feats = feature_map(policy)
    qp = qp_maps(policy, exp.dtype)
    nz = qp["H"].shape[0]
    ro = readout_map(policy, nz, exp.dtype)
    reduced = qp["E"] is not None and not _is_pd(qp["H"])
    if reduced:
        qp, ro = _eliminate_equalities(qp, ro)
        nz = qp["H"].shape[0]
    with torch.no_grad():
        ro["u_fallback"] = _np(policy.fallback_input(1)[0]) if hasattr(policy, "fallback_input") else np.zeros(int(policy.nu))
    est = estimator_map(exp)
    op = {}
    for k in ("x_op", "u_op"):
        v = getattr(policy, k, None)
        if isinstance(v, torch.Tensor):
            op[k] = _np(v)
    obs_names = _obs_names(exp, est)
    meta = {
        "format": FORMAT, "version": VERSION, "structure": s,
        "sizes": {"n_obs": int(policy.n_obs), "n_phi": len(feats["index"]), "nz": int(nz),
                  "m": 0 if qp["G"] is None else int(qp["G"].shape[0]),
                  "p": 0 if qp["E"] is None else int(qp["E"].shape[0]), "nu": int(policy.nu)},
        "names": {"observation": obs_names, "input": list(plant.input_names), "state": list(plant.state_names),
                  "output": list(plant.output_names), "features": feats["names"]},
        "units": "SI, as the plant documents them: states, inputs and outputs in the order of `names` "
                 "(angles in rad, forces in N, distances in m, times in s)",
        "dt": float(plant.dt),
        "plant": getattr(plant, "name", type(plant).__name__),
        "spec": {"name": exp.spec.name, "resolved_yaml": resolved_yaml(exp.spec)},
        "run": {"path": str(run_path) if run_path is not None else None,
                "iteration": None if checkpoint is None else int(checkpoint.get("iteration", -1)),
                "exported_at": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
                "e2eqp_version": __version__},
        "features": {"kind": feats["kind"], "index": feats["index"]},
        "estimator_kind": est["kind"],
        "equalities_eliminated": bool(reduced),
    }
    arrays = {**{k: v for k, v in qp.items() if v is not None}, **ro}
    if op:
        arrays.update({f"op_{k}": v for k, v in op.items()})
    est_arrays = {f"est_{k}": v for k, v in est.items() if isinstance(v, np.ndarray)}
    meta["estimator"] = {k: v for k, v in est.items() if not isinstance(v, np.ndarray)}
    arrays.update(est_arrays)
    arrays.update(solve_form(qp, ro))
    arrays.update(estimator_form(est, meta["sizes"]["n_obs"], meta["sizes"]["nu"]))
    return {"meta": meta, "arrays": arrays}


def _is_pd(H: np.ndarray) -> bool:
    try:
        np.linalg.cholesky(H)
        return True
    except np.linalg.LinAlgError:
        return False


def _eliminate_equalities(qp: dict, ro: dict) -> tuple[dict, dict]:
    """H only semidefinite (e.g. cvxpy's canonical form, whose auxiliary variables carry no
    curvature): substitute z = Z y + E⁺b (Z an orthonormal basis of null(E)), so that the exported
    QP is in y with H_y = ZᵀHZ, which must be positive definite. b = b0 + Fb φ is affine in φ, so
    q, h and the readout offset stay affine: the readout gains d(φ) = d + Fd φ."""
    E, H = qp["E"], qp["H"]
    U, s, Vt = np.linalg.svd(E)
    rank = int(np.sum(s > s[0] * max(E.shape) * np.finfo(float).eps * 10)) if s.size else 0
    if rank < E.shape[0]:
        raise SpecError("export: H is only semidefinite and the equality constraints E are linearly dependent; cannot export")
    Z = Vt[rank:].T
    Ep = np.linalg.pinv(E)  # z_p = E⁺ b = E⁺ b0 + E⁺ Fb φ
    zp0, Zp = Ep @ qp["b0"], Ep @ qp["Fb"]
    Hy = Z.T @ H @ Z
    Hy = 0.5 * (Hy + Hy.T)
    if not _is_pd(Hy):
        raise SpecError("export: the QP's H is not positive definite on the null space of E (the QP's solution is "
                        "not unique); only strictly convex QPs can be exported")
    out = {"H": Hy, "q0": Z.T @ (qp["q0"] + H @ zp0), "Fq": Z.T @ (qp["Fq"] + H @ Zp), "E": None, "b0": None, "Fb": None}
    if qp["G"] is not None:
        out.update({"G": qp["G"] @ Z, "h0": qp["h0"] - qp["G"] @ zp0, "Fh": qp["Fh"] - qp["G"] @ Zp})
    else:
        out.update({"G": None, "h0": None, "Fh": None})
    ro = dict(ro)
    ro["d"] = ro["d"] + ro["C"] @ zp0
    ro["Fd"] = ro["C"] @ Zp
    ro["C"] = ro["C"] @ Z
    return out, ro


def _obs_names(exp, est) -> list[str]:
    plant, policy = exp.plant, exp.policy
    if est["kind"] == "none":
        return list(plant.state_names)
    if est["kind"] == "luenberger":
        names = list(getattr(policy, "state_names", [f"x{i}" for i in range(est["n_state"])]))
        nc = est["n_state"] - len(names)
        return [f"{n}_hat" for n in names] + [f"c{i}_hat" for i in range(nc)]
    T = est["T_ini"]
    return ([f"{u}[t-{T - k}]" for k in range(T) for u in plant.input_names]
            + [f"{y}[t-{T - 1 - k}]" for k in range(T) for y in plant.output_names])
