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

import math
from pathlib import Path

import numpy as np
import torch

from e2eqp_cli.analyze_params import _weight_name, readable_parameters  # noqa: F401 - re-exported (their old home)
from e2eqp_cli.errors import SpecError

# the linear-plant numbers, re-exported (their old home); not the private w → e state-space helper, a 4-tuple
# that stays inside linear_law (docs/architecture.md: no wide positional tuple crosses a module boundary)
from e2eqp_cli.linear_law import (  # noqa: F401
    FAMILY_MAX,
    FAMILY_POINTS,
    LINEAR_RTOL,
    N_OMEGA,
    _linearize_at,
    _perf_weights,
    family_grid,
    family_worst_hinf,
    gain_numbers,
    linear_radius,
    local_gain,
    operating_point,
    plant_is_linear,
    sigma_curve,
)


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
