"""`e2eqp analyze RUN`: what a controls researcher asks of a trained policy.

For every run: the learned parameters θ in readable form (the weight matrices Q, R, P as the
QP uses them, λ's as values, gains as matrices), never their log-parametrizations.

For a linear plant whose policy has an equivalent linear law at the operating point
(unconstrained MPC, `linear_gain`, a projection QP or a bounded MPC in the active region that
contains the operating point), the local law

    u = u_op − K_θ (x − x_op),      K_θ = −∂u/∂x at x_op  (autograd through the QP layer),

is checked to hold on a neighbourhood (the radius is reported), and the closed loop
``x⁺ = (A − B K_θ) x + Bw w``, ``e = [Q_e^½ x; R_e^½ u]`` is analysed exactly: eigenvalues,
the H2 and H∞ norms from w to e (`baselines.h2_norm`, `baselines.hinf_norm`), next to the
baselines the spec's plant admits: the H2-optimal (LQR) gain, the minimal-γ H∞ state feedback
(game Riccati) and, for a randomized plant, the common-Lyapunov LMI gain over the family's
vertices with its certified γ; for a family every gain's true worst-case H∞ norm over a grid
of the family is given too. The performance weights are the loss's (Q_e, R_e of a gain-ratio
loss; Q, R of a quadratic loss).

Everything is written to ``analysis.json`` in the run directory.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import torch

from e2eqp_cli.errors import SpecError

#: points per randomized parameter of the worst-case grid (fewer when there are many parameters)
FAMILY_POINTS = 41
#: most plants on the worst-case grid
FAMILY_MAX = 2000
#: uniform frequency grid (rad/sample) of the vectorized family sweep; the worst plants are then
#: refined exactly with `hinf_norm`
N_OMEGA = 1024
#: relative deviation from the linear law below which the law "holds" at a radius
LINEAR_RTOL = 1e-6


# ------------------------------------------------------------------------- readable parameters
def readable_parameters(exp) -> dict[str, dict]:
    """θ as the policy uses it, by name: {"value": nested list, "learned": bool, "note": str}.

    PD weights appear as their matrix W (with `diag` when diagonal), `log_*` scalars as their
    exponential, everything else as it is. Fixed weights are listed too (learned = False) so
    that a reader sees the whole QP, not just what moved.
    """
    from e2eqp_cli.policies.base import PDWeight

    out: dict[str, dict] = {}
    seen: set[int] = set()
    for root_name, root in (("policy", exp.policy), ("estimator", exp.estimator)):
        for mname, mod in root.named_modules():
            if isinstance(mod, PDWeight):
                W = mod().detach().double().cpu().numpy()
                for p in mod.parameters(recurse=False):
                    seen.add(id(p))
                name = _weight_name(mod, root_name, mname)
                entry = {"learned": bool(mod.learned), "shape": list(W.shape)}
                if np.allclose(W, np.diag(np.diag(W))):
                    entry["diag"] = np.diag(W).tolist()
                else:
                    entry["value"] = W.tolist()
                entry["note"] = (
                    f"W = diag(exp ℓ), {mod.parametrization}"
                    if mod.learned and mod.parametrization == "log_diag"
                    else "W = LLᵀ (Cholesky)"
                    if mod.learned
                    else "fixed"
                )
                out[name] = entry
        for pname, p in root.named_parameters():
            if id(p) in seen:
                continue
            v = p.detach().double().cpu()
            leaf = pname.rsplit(".", 1)[-1]
            prefix = pname[: -len(leaf)]
            if leaf.startswith("log_"):
                name = f"{root_name}.{prefix}{leaf[4:]}"
                out[name] = {"value": torch.exp(v).tolist(), "learned": bool(p.requires_grad),
                             "shape": list(v.shape), "note": f"exp({leaf})"}
            else:
                name = f"{root_name}.{prefix}{leaf.removesuffix('_param')}"
                out[name] = {"value": v.tolist(), "learned": bool(p.requires_grad), "shape": list(v.shape)}
    return out


def _weight_name(mod, root_name: str, mname: str) -> str:
    what = getattr(mod, "what", "") or ""
    if what.startswith(root_name + "."):
        leaf = what.rsplit(".", 1)[-1]
        return f"{root_name}.{leaf}"
    return f"{root_name}.{mname}"


# ------------------------------------------------------------------------- linearity checks
def operating_point(plant) -> tuple[str, np.ndarray, np.ndarray]:
    """(name, x_op, u_op) of the plant's first declared equilibrium (the origin if none)."""
    ops = plant.operating_points()
    if "origin" in ops:
        name = "origin"
    elif ops:
        name = next(iter(ops))
    else:
        return "origin", np.zeros(plant.nx), np.zeros(plant.nu)
    x0, u0 = ops[name]()
    return name, np.asarray(x0, dtype=np.float64), np.asarray(u0, dtype=np.float64)


def plant_is_linear(plant, x_op, u_op, p: dict | None = None, seed: int = 0) -> tuple[bool, float]:
    """Whether f(x, u, w) = f(x_op, u_op, 0) + A δx + B δu + Bw w holds at random points of
    unit scale (relative residual < 1e-9): (linear?, the largest relative residual)."""
    A, B, Bw = (t.numpy() for t in plant.linearize(torch.as_tensor(x_op), torch.as_tensor(u_op), p))
    g = torch.Generator().manual_seed(seed)
    M = 8
    dx = torch.randn(M, plant.nx, generator=g, dtype=torch.float64)
    du = torch.randn(M, plant.nu, generator=g, dtype=torch.float64)
    w = torch.randn(M, plant.nw, generator=g, dtype=torch.float64)
    x = torch.as_tensor(x_op)[None] + dx
    u = torch.as_tensor(u_op)[None] + du
    pb = {k: torch.full((M,), float(v), dtype=torch.float64) for k, v in (p or {}).items()}
    with torch.no_grad():
        f = plant.step(x, u, w, pb).numpy()
        f0 = plant.step(torch.as_tensor(x_op)[None], torch.as_tensor(u_op)[None], None,
                        {k: v[:1] for k, v in pb.items()}).numpy()
    pred = f0 + dx.numpy() @ A.T + du.numpy() @ B.T + (w.numpy() @ Bw.T if plant.nw else 0.0)
    res = float(np.abs(f - pred).max() / max(1.0, np.abs(f).max()))
    return res < 1e-9, res


def local_gain(policy, x_op: np.ndarray, dtype=torch.float64) -> tuple[np.ndarray, np.ndarray]:
    """(u(x_op), K) with K = −∂u/∂x at x_op (nu, nx), by autograd through the policy (the QP
    layer's implicit derivative: the affine law of the active set at x_op)."""
    x = torch.as_tensor(x_op, dtype=dtype)

    def f(z):
        u, _ = policy(z[None])
        return u[0]

    with torch.no_grad():
        u0 = f(x).double().numpy()
    J = torch.autograd.functional.jacobian(f, x)
    return u0, -J.double().numpy()


def linear_radius(policy, x_op, u_op_pol, K, scales=None, seed: int = 0, dtype=torch.float64) -> dict:
    """The largest tested radius r (‖δx‖∞) at which u(x_op + δx) = u(x_op) − K δx holds for
    random directions (relative error < LINEAR_RTOL), and the error at each radius."""
    if scales is None:
        scales = [1e-3, 1e-2, 1e-1, 1.0, 10.0]
    g = torch.Generator().manual_seed(seed)
    nx = len(x_op)
    D = torch.rand(16, nx, generator=g, dtype=torch.float64) * 2 - 1
    D = torch.cat([D, torch.eye(nx, dtype=torch.float64), -torch.eye(nx, dtype=torch.float64)])
    errs, holds, ok = [], 0.0, True
    for r in scales:
        dx = r * D
        with torch.no_grad():
            u, _ = policy((torch.as_tensor(x_op)[None] + dx).to(dtype))
        u = u.double().numpy()
        pred = u_op_pol[None] - dx.numpy() @ K.T
        e = float(np.abs(u - pred).max() / max(1e-12, np.abs(pred - u_op_pol[None]).max()))
        errs.append(e)
        ok = ok and e < LINEAR_RTOL
        if ok:
            holds = r
    return {"radius": holds, "scales": list(scales), "relative_error": errs}


# ------------------------------------------------------------------------- closed-loop numbers
def _perf_weights(spec, nx: int, nu: int) -> tuple[np.ndarray, np.ndarray, str]:
    from e2eqp_cli.policies.linear_gain import _loss_weights

    loss = spec.objective.loss
    Q, R = _loss_weights(loss, nx, nu)
    what = "Q_e, R_e of the gain-ratio loss" if loss.kind == "gain_ratio" else "Q, R of the quadratic loss"
    return Q, R, what


def _closed_loop(A, B, Bw, K, Qe, Re):
    """(Acl, Bcl, Ccl, Dcl) of w → e; R may be only PSD here (a quadratic loss with R = 0)."""
    from e2eqp_cli.baselines import closed_loop
    from e2eqp_cli.baselines._checks import psd_sqrt

    if np.linalg.eigvalsh(0.5 * (Re + Re.T)).min() > 0:
        return closed_loop(A, B, Bw, K, Qe, Re)
    Acl = A - B @ K
    C = np.vstack([psd_sqrt(Qe), -psd_sqrt(Re) @ K])
    return Acl, Bw.copy(), C, np.zeros((C.shape[0], Bw.shape[1]))


def gain_numbers(K, A, B, Bw, Qe, Re) -> dict:
    """Eigenvalues, spectral radius, H2 and H∞ norm (and its peak frequency) of w → e under u = −Kx."""
    from e2eqp_cli.baselines import h2_norm, hinf_norm

    cl = _closed_loop(A, B, Bw, np.atleast_2d(K), Qe, Re)
    eig = np.linalg.eigvals(cl[0])
    hinf, w = hinf_norm(*cl, return_omega=True)
    return {
        "K": np.atleast_2d(K).tolist(),
        "eigenvalues": [[float(z.real), float(z.imag)] for z in eig],
        "spectral_radius": float(np.abs(eig).max()),
        "h2_norm": h2_norm(*cl),
        "hinf_norm": float(hinf),
        "hinf_omega": float(w),
    }


def sigma_curve(K, A, B, Bw, Qe, Re, omegas) -> np.ndarray:
    """σ_max T(e^{jω}) of w → e at each ω (inf where unstable)."""
    from e2eqp_cli.baselines import freq_gain

    return freq_gain(*_closed_loop(A, B, Bw, np.atleast_2d(K), Qe, Re), omegas)


def family_grid(randomize: dict, n: int = FAMILY_POINTS, max_points: int = FAMILY_MAX) -> tuple[list[str], np.ndarray]:
    """Names and a tensor grid (vertices included) over the randomized parameters' supports."""
    names = list(randomize)
    if not names:
        return [], np.zeros((1, 0))
    per = max(2, min(n, int(math.floor(max_points ** (1.0 / len(names))))))
    axes = []
    for k in names:
        lo, hi = (float(v) for v in randomize[k].support)
        axes.append(np.linspace(lo, hi, per) if hi > lo else np.array([lo]))
    return names, np.array(list(itertools.product(*axes)))


def _linearize_at(plant, x_op, u_op, names, point):
    A, B, Bw = plant.linearize(torch.as_tensor(x_op), torch.as_tensor(u_op),
                               {k: float(v) for k, v in zip(names, point)})
    return A.numpy(), B.numpy(), Bw.numpy()


def family_worst_hinf(gains: dict[str, np.ndarray], plant, x_op, u_op, randomize, Bw_nom, Qe, Re,
                      refine: int = 4, n: int = FAMILY_POINTS) -> tuple[dict, dict]:
    """True worst-case H∞ norm over a grid of the family, per gain (name -> K).

    A vectorized sweep of σ_max on N_OMEGA frequencies over every grid plant locates each gain's
    worst plants; the `refine` worst are evaluated exactly with `baselines.hinf_norm`. The
    disturbance input is the nominal plant's (as in the LMI design). Returns (per gain:
    {value, params, omega}, {grid points, names})."""
    from e2eqp_cli.baselines import hinf_norm
    from e2eqp_cli.baselines._checks import psd_sqrt

    names, pts = family_grid(randomize, n)
    mats = [_linearize_at(plant, x_op, u_op, names, pt) for pt in pts]
    A = np.stack([m[0] for m in mats])
    B = np.stack([m[1] for m in mats])
    n = A.shape[1]
    om = np.linspace(0.0, math.pi, N_OMEGA)
    z = np.exp(1j * om)
    out = {}
    for label, K in gains.items():
        K = np.atleast_2d(K)
        Acl = A - B @ K
        rho = np.abs(np.linalg.eigvals(Acl)).max(axis=1)
        if np.any(rho >= 1.0 - 1e-12):
            i = int(np.argmax(rho))
            out[label] = {"value": math.inf, "params": dict(zip(names, pts[i].tolist())), "omega": math.nan,
                          "unstable_plants": int((rho >= 1.0 - 1e-12).sum())}
            continue
        C = np.vstack([psd_sqrt(Qe), -psd_sqrt(Re) @ K])
        Mz = z[None, :, None, None] * np.eye(n) - Acl[:, None]
        X = np.linalg.solve(Mz, np.broadcast_to(Bw_nom.astype(complex), Mz.shape[:2] + Bw_nom.shape))
        G = C @ X
        g = np.linalg.svd(G, compute_uv=False)[..., 0]
        peak = g.max(axis=1)
        best = (-1.0, 0, math.nan)
        for i in np.argsort(-peak)[:refine]:
            val, w = hinf_norm(*_closed_loop(A[i], B[i], Bw_nom, K, Qe, Re), return_omega=True)
            if val > best[0]:
                best = (float(val), int(i), float(w))
        val, i, w = best
        out[label] = {"value": val, "params": dict(zip(names, pts[i].tolist())), "omega": w}
    return out, {"names": names, "points": int(len(pts))}


# ------------------------------------------------------------------------------ the analysis
def linear_analysis(exp, family_points: int = FAMILY_POINTS) -> dict:
    """The linear-law analysis of an experiment at its current θ (see the module docstring).
    Returns {"applicable": False, "reason": ...} when the plant or the policy is not linear."""
    spec, plant, policy = exp.spec, exp.plant, exp.policy
    op, x_op, u_op = operating_point(plant)
    refused = _not_applicable(spec, plant, policy, op, x_op, u_op)
    if refused is not None:
        return refused
    u_pol, K = local_gain(policy, x_op, exp.dtype)
    lin = linear_radius(policy, x_op, u_pol, K, dtype=exp.dtype)
    A, B, Bw = (t.numpy() for t in plant.linearize(torch.as_tensor(x_op), torch.as_tensor(u_op)))
    nx, nu = plant.nx, plant.nu
    bw_note = "the plant's disturbance input Bw"
    if Bw.shape[1] == 0:
        Bw = np.eye(nx)
        bw_note = "Bw = I (the plant has no disturbance input: w enters every state)"
    Qe, Re, wnote = _perf_weights(spec, nx, nu)
    rep: dict = {
        "applicable": True,
        "operating_point": op,
        "x_op": x_op.tolist(),
        "u_op": u_op.tolist(),
        "u_policy_at_op": u_pol.tolist(),
        "linear_law": lin,
        "A": A.tolist(), "B": B.tolist(), "Bw": Bw.tolist(), "Bw_note": bw_note,
        "Q_e": Qe.tolist(), "R_e": Re.tolist(), "weights_note": wnote,
        "state_names": list(plant.state_names), "input_names": list(plant.input_names),
        "controllers": {},
    }
    ctrl = rep["controllers"]
    ctrl["learned"] = {"label": "K_θ (learned)", **gain_numbers(K, A, B, Bw, Qe, Re)}
    notes = []
    gains = {"learned": K}
    R_pd = _baseline_gains(ctrl, gains, notes, A, B, Bw, Qe, Re)
    randomize = spec.plant.randomize
    if randomize:
        rep["family"] = {k: list(map(float, v.support)) for k, v in randomize.items()}
        if R_pd:
            try:
                from e2eqp_cli import baselines
                from e2eqp_cli.policies.context import family_vertices

                verts = family_vertices(plant, randomize)
                Kl, gc = baselines.lmi_hinf_family(verts, Bw, Qe, Re)
                ctrl["LMI"] = {"label": "K_LMI (common Lyapunov)", "gamma_cert": float(gc),
                               **gain_numbers(Kl, A, B, Bw, Qe, Re)}
                gains["LMI"] = Kl
                notes.append(f"the LMI certificate covers the convex hull of the {len(verts)} vertex plants; "
                             "it bounds the family when (A, B) is affine in the randomized parameters")
            except Exception as exc:  # noqa: BLE001
                notes.append(f"K_LMI: {exc}")
        wc, grid = family_worst_hinf(gains, plant, x_op, u_op, randomize, Bw, Qe, Re, n=family_points)
        rep["family_grid"] = grid
        for k, v in wc.items():
            ctrl[k]["worst_case_hinf"] = v
    _relative_numbers(ctrl)
    if lin["radius"] == 0.0:
        notes.append("the policy is not linear on the smallest tested neighbourhood of the operating point "
                     f"(relative error {lin['relative_error'][0]:.2g} at ‖δx‖∞ = {lin['scales'][0]:g}): "
                     "K_θ is its derivative there, the norms are those of that linearization")
    rep["notes"] = notes
    return rep


def _not_applicable(spec, plant, policy, op: str, x_op, u_op) -> dict | None:
    """Why the linear analysis does not apply (an estimator, a partial observation, a nonlinear plant),
    or None."""
    if spec.estimator.kind != "none":
        return {"applicable": False,
                "reason": f"the policy acts on an estimate (estimator `{spec.estimator.kind}`), not the state: "
                          "the closed loop includes the observer"}
    if getattr(policy, "n_obs", plant.nx) != plant.nx:
        return {"applicable": False, "reason": f"the policy observes {policy.n_obs} values, not the {plant.nx} states"}
    linear, res = plant_is_linear(plant, x_op, u_op, None)
    if not linear:
        return {"applicable": False,
                "reason": f"plant `{plant.name}` is not linear (relative residual of its linearization "
                          f"at `{op}`: {res:.2g}); closed-loop H2/H∞ norms need a linear plant"}
    return None


def _baseline_gains(ctrl: dict, gains: dict, notes: list, A, B, Bw, Qe, Re) -> bool:
    """K_H2 and K_H∞ of the linearization, into `ctrl` and `gains` (or a note why not); whether R ≻ 0."""
    from e2eqp_cli import baselines

    R_pd = np.linalg.eigvalsh(0.5 * (Re + Re.T)).min() > 0
    if R_pd:
        try:
            K2 = baselines.h2_optimal_gain(A, B, Bw, Qe, Re)
            ctrl["H2"] = {"label": "K_H2 (LQR)", **gain_numbers(K2, A, B, Bw, Qe, Re)}
            gains["H2"] = K2
        except Exception as exc:  # noqa: BLE001 - a baseline that does not exist is reported
            notes.append(f"K_H2: {exc}")
        try:
            Kinf, gmin = baselines.hinf_state_feedback(A, B, Bw, Qe, Re)
            ctrl["Hinf"] = {"label": "K_H∞ (game Riccati)", "gamma_min": float(gmin),
                            **gain_numbers(Kinf, A, B, Bw, Qe, Re)}
            gains["Hinf"] = Kinf
        except Exception as exc:  # noqa: BLE001
            notes.append(f"K_H∞: {exc}")
    else:
        notes.append("the input weight is singular (R = 0): no LQR or H∞ baseline (they need R ≻ 0)")
    return R_pd


def _relative_numbers(ctrl: dict) -> None:
    """Each controller's H2 and H∞ norms relative to the optimum, its worst case relative to K_LMI's."""
    opt2 = ctrl.get("H2", {}).get("h2_norm")
    optinf = ctrl.get("Hinf", {}).get("gamma_min")
    for c in ctrl.values():
        if opt2:
            c["h2_vs_optimum"] = c["h2_norm"] / opt2 - 1.0
        if optinf:
            c["hinf_vs_gamma_min"] = c["hinf_norm"] / optinf - 1.0
    if "worst_case_hinf" in ctrl.get("LMI", {}):
        ref = ctrl["LMI"]["worst_case_hinf"]["value"]
        for c in ctrl.values():
            c["worst_vs_lmi"] = c["worst_case_hinf"]["value"] / ref - 1.0


def analyze_run(run_dir: Path) -> dict:
    """The analysis of a run directory's trained policy; writes ``analysis.json`` there."""
    from e2eqp_cli.experiments.robust import _jsonable, load_run
    from e2eqp_cli.runs import RunDir

    run_dir = Path(run_dir)
    if not (run_dir / "checkpoint.pt").exists():
        raise SpecError(f"{run_dir}: no checkpoint.pt (the run has not finished an iteration); nothing to analyse")
    ls, exp = load_run(run_dir)
    spec = ls.spec
    rep = {
        "spec": spec.name,
        "run": str(run_dir),
        "plant": spec.plant.kind,
        "policy": spec.policy.structure,
        "objective": {
            "loss": spec.objective.loss.kind,
            "rho_w": spec.objective.over_disturbances.kind,
            "rho_p": spec.objective.over_plants.kind,
        },
        "parameters": readable_parameters(exp),
        "linear": linear_analysis(exp),
    }
    rep = _jsonable(rep)
    RunDir(run_dir).write_json(run_dir / "analysis.json", rep)
    rep["path"] = str(run_dir / "analysis.json")
    return rep


# ------------------------------------------------------------------------------ text rendering
def _fmt(v, p: int = 5) -> str:
    if v is None:
        return "—"
    if isinstance(v, float) and not math.isfinite(v):
        return "∞ (unstable)" if v > 0 else str(v)
    return f"{v:.{p}g}"


def _fmt_matrix(M) -> str:
    a = np.asarray(M, dtype=float)
    if a.ndim == 0:
        return f"{float(a):.5g}"
    if a.ndim == 1:
        return "[" + ", ".join(f"{x:.5g}" for x in a) + "]"
    return "[" + "; ".join(", ".join(f"{x:.5g}" for x in row) for row in a) + "]"


def parameter_rows(rep: dict) -> list[tuple[str, str, str]]:
    """(name, value, note) rows of the readable parameters."""
    rows = []
    for name, e in rep["parameters"].items():
        if "diag" in e:
            val = "diag " + _fmt_matrix(e["diag"])
        else:
            a = np.asarray(e["value"], dtype=float)
            val = _fmt_matrix(a) if a.size <= 24 else f"{'×'.join(map(str, a.shape))} array, |max| {np.abs(a).max():.4g}"
        rows.append((name, val, ("learned" if e["learned"] else "fixed") + (f"; {e['note']}" if e.get("note") and e["note"] != "fixed" else "")))
    return rows


def controller_rows(rep: dict) -> tuple[list[str], list[list[str]]]:
    """Column names and one row per controller of the linear analysis."""
    lin = rep["linear"]
    ctrl = lin["controllers"]
    cols = ["controller", "K", "ρ(A−BK)", "‖T‖₂", "‖T‖₂ vs K_H2", "‖T‖∞", "ω peak", "‖T‖∞ vs γ_min"]
    fam = any("worst_case_hinf" in c for c in ctrl.values())
    if fam:
        cols += ["worst ‖T‖∞ family", "at", "vs LMI"]
    cols += ["certified γ"]
    rows = []
    for c in ctrl.values():
        r = [
            c["label"], _fmt_matrix(c["K"]), _fmt(c["spectral_radius"], 4), _fmt(c["h2_norm"]),
            _pct(c.get("h2_vs_optimum")), _fmt(c["hinf_norm"]), _fmt(c["hinf_omega"], 3),
            _pct(c.get("hinf_vs_gamma_min")),
        ]
        if fam:
            wc = c.get("worst_case_hinf", {})
            at = ", ".join(f"{k}={v:.3g}" for k, v in wc.get("params", {}).items())
            r += [_fmt(wc.get("value")), at, _pct(c.get("worst_vs_lmi"))]
        r += [_fmt(c.get("gamma_cert", c.get("gamma_min")))
              + (" (LMI)" if "gamma_cert" in c else " (γ_min)" if "gamma_min" in c else "")]
        rows.append(r)
    return cols, rows


def _pct(v) -> str:
    return "—" if v is None else f"{v * 100:+.3f}%"


__all__ = ["analyze_run", "linear_analysis", "readable_parameters", "gain_numbers", "sigma_curve",
           "family_worst_hinf", "controller_rows", "parameter_rows"]


def resolve_run(target: Path, out_root: Path) -> Path:
    """A run directory, or a spec file's newest run under `out_root` (SpecError if none)."""
    from e2eqp_cli.config import load_spec
    from e2eqp_cli.runs import resolve_target, runs_of

    run_dir, spec_path = resolve_target(Path(target), Path(out_root))
    if run_dir is not None:
        return Path(run_dir)
    name = load_spec(spec_path).spec.name
    runs = runs_of(out_root, name)
    if not runs:
        raise SpecError(f"{target}: no runs of `{name}` under {out_root}; train it first (e2eqp train {target})")
    return runs[-1]


def render(rep: dict, console) -> None:
    """Print the analysis as rich tables (the CLI's job; the library only computes)."""
    from rich.table import Table

    from e2eqp_cli.compare import print_table

    t = Table(title=f"{rep['spec']}: learned parameters ({rep['policy']} policy)", title_justify="left")
    for c in ("parameter", "value", "status"):
        t.add_column(c)
    for row in parameter_rows(rep):
        t.add_row(*row)
    print_table(console, t)
    lin = rep["linear"]
    if not lin["applicable"]:
        console.print(f"no linear analysis: {lin['reason']}", highlight=False)
    else:
        law = lin["linear_law"]
        console.print(
            f"linear law u = u_op − K (x − x_op) at `{lin['operating_point']}` (x_op = {_fmt_matrix(lin['x_op'])}); "
            f"holds to ‖δx‖∞ ≤ {law['radius']:g} (relative error ≤ {LINEAR_RTOL:g}; tested up to {max(law['scales']):g}). "
            f"Performance e = [Q_e^½ x; R_e^½ u] with {lin['weights_note']}; w enters through {lin['Bw_note']}.",
            highlight=False, soft_wrap=True,
        )
        cols, rows = controller_rows(rep)
        t = Table(title=f"{rep['spec']}: closed loop w → e, learned vs baselines (norms not squared)", title_justify="left")
        for c in cols:
            t.add_column(c, justify="left" if c in ("controller", "K", "at") else "right")
        for r in rows:
            t.add_row(*r)
        print_table(console, t)
        for c in lin["controllers"].values():
            eig = ", ".join(f"{re:.4g}{im:+.4g}j" if abs(im) > 1e-12 else f"{re:.4g}" for re, im in c["eigenvalues"])
            console.print(f"  eig(A − B K) of {c['label']}: {eig}", highlight=False)
        if "family" in lin:
            fam = ", ".join(f"{k} ∈ [{a:g}, {b:g}]" for k, (a, b) in lin["family"].items())
            console.print(f"  family: {fam}; worst case over a grid of {lin['family_grid']['points']} plants "
                          f"(vectorized sweep on {N_OMEGA} frequencies, worst plants refined exactly)", highlight=False)
        for n in lin["notes"]:
            console.print(f"  [yellow]note[/]: {n}", highlight=False)
    console.print(f"written: {rep['path']}", highlight=False)
