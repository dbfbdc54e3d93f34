"""`e2eqp report`: the figures of one run, as PNGs in its figures/ folder.

- ``training_curve.png``: the training objective with its risk operator named (one line when
  ρ_w = ρ_p = mean, where L is the mean J), and the learned parameters as the QP uses them
  (weights, not their logarithms) over the iterations;
- ``trajectories.png``: closed-loop rollouts of the trained policy on the evaluation fleet's
  first vehicles, every state, input and disturbance in its unit, the input bounds drawn, and
  a legend naming each rollout (vehicle index, plant parameters, initial state, bank frequency);
- ``fleet.png`` (when the run has an eval.json with its per-vehicle CSV): a histogram and the
  empirical CDF of every evaluation metric, in its unit;
- ``frequency.png`` (linear plant and locally linear policy): σ_max T(e^{jω}) of the closed loop
  w → e of the learned gain next to the baselines' (see `e2eqp_cli.analyze`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from e2eqp_cli.errors import SpecError
from e2eqp_cli.runs import RunDir, resolve_target, runs_of


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _label(name: str, unit: str) -> str:
    return f"{name} ({unit})" if unit else name


def _load_exp(run: RunDir):
    from e2eqp_cli.assemble import load_trained

    return load_trained(run.path)  # weights_only: no pickle runs


# ------------------------------------------------------------------------------ training curve
def risk_label(spec) -> tuple[str, bool]:
    """('L = …' naming the nested risk operators, whether L is simply the mean of J)."""
    def op(r):
        k = r.kind
        for arg in ("beta", "alpha"):
            v = getattr(r, arg, None)
            if v is not None:
                return f"{k}({'β' if arg == 'beta' else 'α'}={v:g})"
        return k

    rw, rp = spec.objective.over_disturbances, spec.objective.over_plants
    if rw.kind == "mean" and rp.kind == "mean":
        return "L = mean J over all rollouts (ρ_w = ρ_p = mean)", True
    return f"L = ρ_p(ρ_w(J)), ρ_w = {op(rw)} over a plant's rollouts, ρ_p = {op(rp)} over plants", False


def _readable_history(rows: list[dict]) -> dict[str, np.ndarray]:
    """Learned parameters per iteration, as the QP uses them: exp of log-diagonals and log-λ's."""
    hist: dict[str, list] = {}
    for r in rows:
        for k, v in (r.get("params") or {}).items():
            a = np.asarray(v, dtype=float).reshape(-1)
            parts = k.split(".")
            if parts[-1] == "log_diag" and len(parts) >= 2:  # a PD weight: W = diag(exp ℓ)
                mod = parts[-2]
                name, a = f"{mod[:-1] if mod.endswith('w') and len(mod) > 1 else mod} diag", np.exp(a)
            elif parts[-1].startswith("log_"):
                name, a = parts[-1][4:], np.exp(a)
            else:
                name = parts[-1]
            hist.setdefault(name, []).append(a)
    out = {}
    for k, v in hist.items():
        if len({len(a) for a in v}) == 1:
            out[k] = np.stack(v)
    return out


def training_curve(run: RunDir) -> Path:
    from e2eqp_cli.config import load_spec

    plt = _plt()
    rows = [r for r in run.read_metrics() if "iteration" in r]
    if not rows:
        raise SpecError(f"{run.path}: metrics.jsonl has no iterations yet")
    spec = load_spec(run.resolved).spec
    it = np.array([r["iteration"] for r in rows])
    loss = np.array([r["loss"] for r in rows], dtype=float)
    hist = _readable_history(rows)
    small = {k: v for k, v in hist.items() if v.shape[1] <= 6}
    ncol = 2 if small else 1
    fig, axes = plt.subplots(1, ncol, figsize=(6.2 * ncol, 3.8))
    axes = np.atleast_1d(axes)
    ax = axes[0]
    lab, is_mean = risk_label(spec)
    ax.plot(it, loss, lw=1.6, color="C0", label=lab)
    if not is_mean and all(r.get("J_mean") is not None for r in rows):
        ax.plot(it, [r["J_mean"] for r in rows], lw=1, alpha=0.7, color="C1", label="mean J over the batch")
    if all(r.get("J_max") is not None for r in rows) and not (spec.objective.over_disturbances.kind == "max"
                                                           and spec.objective.over_plants.kind == "max"):
        ax.plot(it, [r["J_max"] for r in rows], lw=0.8, ls="--", alpha=0.6, color="C3", label="max J over the batch")
    skipped = [r["iteration"] for r in rows if r.get("skipped")]
    if skipped:
        ax.plot(skipped, np.interp(skipped, it, loss), "rx", label="skipped step (non-finite)")
    vals = loss[np.isfinite(loss)]
    if vals.size and np.all(vals > 0) and vals.max() / max(vals.min(), 1e-300) > 20:
        ax.set_yscale("log")
    loss_kind = spec.objective.loss.kind
    unit = "G = Σ‖e‖²/Σ‖w‖² (dimensionless)" if loss_kind == "gain_ratio" else "quadratic cost J (loss units)"
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("training iteration")
    ax.set_ylabel(f"objective: {unit}", fontsize=8)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(f"{spec.name}: training objective (T = {rows[-1].get('T', spec.objective.horizon)} steps)", fontsize=9)
    if small:
        ax2 = axes[1]
        for j, (k, v) in enumerate(small.items()):
            for c in range(v.shape[1]):
                ax2.plot(it[: len(v)], v[:, c], color=f"C{j}", lw=1.2, ls=["-", "--", ":", "-."][c % 4],
                         label=f"{k}[{c}]" if v.shape[1] > 1 else k)
        if all(np.all(v > 0) for v in small.values()):
            ax2.set_yscale("log")
        ax2.set_xlabel("training iteration")
        ax2.set_ylabel("learned parameter value (as the QP uses it)", fontsize=8)
        ax2.grid(alpha=0.3)
        ax2.legend(fontsize=7, ncol=2)
        ax2.set_title("learned parameters θ (weights, not their logarithms)", fontsize=9)
    fig.tight_layout()
    run.figures.mkdir(exist_ok=True)
    path = run.figures / "training_curve.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


# -------------------------------------------------------------------------------- trajectories
def _bounds(exp):
    """(plant bounds, policy bounds): each (lo, hi) numpy (nu,) or None."""
    pb = exp.plant.input_bounds()
    pb = None if pb is None else tuple(np.asarray(b, dtype=float) for b in pb)
    pol = None
    lo, hi = getattr(exp.policy, "u_lo", None), getattr(exp.policy, "u_hi", None)
    if lo is not None and hi is not None:
        pol = (np.asarray(lo.detach().cpu(), dtype=float), np.asarray(hi.detach().cpu(), dtype=float))
        if not (np.isfinite(pol[0]).any() or np.isfinite(pol[1]).any()):
            pol = None
    return pb, pol


def _rollout_label(i: int, batch, plant, randomized: list[str]) -> str:
    parts = [f"vehicle {i}"]
    ps = [f"{k}={float(batch.p[k][i]):.3g}" for k in randomized if k in batch.p]
    if ps:
        parts.append(", ".join(ps))
    x0 = batch.x0[i].detach().cpu().numpy()
    if np.any(x0 != 0):
        parts.append("x0=[" + ", ".join(f"{v:.2g}" for v in x0[:6]) + (", …" if len(x0) > 6 else "") + "]")
    else:
        parts.append("x0=0")
    if batch.omega is not None:
        parts.append(f"ω={float(batch.omega[i]):.3g} rad/sample")
    return "; ".join(parts)


def _draw_inputs(axes, t, u, pick, plant, exp) -> None:
    """One axis per input: the picked rollouts' inputs, the plant's and the policy's bounds."""
    pb, pol = _bounds(exp)
    for k in range(u.shape[2]):
        a = axes[k]
        for j, b in enumerate(pick):
            a.step(t[:-1], u[:, b, k], where="post", lw=1, color=f"C{j}")
        name = plant.input_names[k]
        a.set_ylabel(_label(name, plant.unit(name)), fontsize=8)
        for bnds, style, what in ((pb, dict(color="k", ls="--", lw=0.9), "actuator limit (plant)"),
                                  (pol, dict(color="r", ls=":", lw=1.1), "policy bound (QP constraint)")):
            if bnds is None:
                continue
            drawn = False
            for v in (bnds[0][k], bnds[1][k]):
                if math.isfinite(v):
                    a.axhline(v, label=what if not drawn else None, **style)
                    drawn = True
            if drawn:
                a.legend(fontsize=7, loc="upper right")
        if pb is not None:
            lo, hi = pb[0][k], pb[1][k]
            ulo, uhi = np.nanmin(u[:, pick, k]), np.nanmax(u[:, pick, k])
            if math.isfinite(lo) and math.isfinite(hi):
                span = hi - lo
                a.set_ylim(min(lo, ulo) - 0.08 * span, max(hi, uhi) + 0.08 * span)


def trajectories(run: RunDir, n: int = 4) -> Path | None:
    """Closed-loop rollouts of the trained policy on the first `n` vehicles of the eval fleet."""
    from e2eqp_cli.evaluate import evaluate_experiment

    plt = _plt()
    ls, exp = _load_exp(run)
    spec = ls.spec
    traj, _, batch = evaluate_experiment(exp, fleet=n, seed=spec.eval.seed)
    x = traj.x.cpu().numpy()
    u = traj.u.cpu().numpy()
    w = traj.w.cpu().numpy()
    n = min(n, x.shape[1])
    if batch.omega is not None and n < x.shape[1]:  # a sinusoid bank: frequencies spread on a log scale
        om = batch.omega.detach().cpu().numpy()
        targets = np.geomspace(max(om[om > 0].min(), 1e-3), min(om.max(), 1.0), n - 1)
        pick = np.unique([int(np.argmin(om))] + [int(np.argmin(np.abs(om - g))) for g in targets])
    else:
        pick = np.arange(n)
    t = np.arange(x.shape[0]) * exp.plant.dt
    plant = exp.plant
    nx, nu = x.shape[2], u.shape[2]
    nw = w.shape[2] if w.ndim == 3 and np.any(w[:, pick] != 0) else 0
    rows = nx + nu + (1 if nw else 0)
    height = 1.45 * rows + 0.6 + 0.17 * (len(pick) + 2)
    fig, axes = plt.subplots(rows, 1, figsize=(8.5, height), sharex=True)
    axes = np.atleast_1d(axes)
    randomized = list(spec.plant.randomize if spec.eval.randomize is None else spec.eval.randomize)
    lines = []
    for j, b in enumerate(pick):
        for i in range(nx):
            ln, = axes[i].plot(t, x[:, b, i], lw=1, color=f"C{j}")
            if i == 0:
                lines.append((ln, _rollout_label(int(b), batch, plant, randomized)))
    for i in range(nx):
        axes[i].set_ylabel(_label(plant.state_names[i], plant.unit(plant.state_names[i])), fontsize=8)
    _draw_inputs(axes[nx:nx + nu], t, u, pick, plant, exp)
    if nw:
        a = axes[-1]
        for j, b in enumerate(pick):
            for c in range(w.shape[2]):
                a.step(t[:-1], w[:, b, c], where="post", lw=0.9, color=f"C{j}", ls=["-", "--", ":"][c % 3])
        dn = list(plant.disturbance_names)
        units = {plant.unit(d) for d in dn}
        a.set_ylabel(_label("disturbance w", units.pop() if len(units) == 1 else ""), fontsize=8)
        if len(dn) > 1:
            a.text(0.01, 0.95, "channels: " + ", ".join(f"{d} ({s})" for d, s in zip(dn, ["—", "--", "··"])),
                   transform=a.transAxes, fontsize=7, va="top")
    axes[-1].set_xlabel("time (s)")
    for a in axes:
        a.grid(alpha=0.3)
    fig.legend([ln for ln, _ in lines], [s for _, s in lines], loc="upper center", fontsize=7,
               ncol=1, frameon=False, bbox_to_anchor=(0.5, 1.0 - 0.2 / height))
    top = 1.0 - 0.16 * (len(pick) + 1.2) / height
    fig.suptitle(f"{spec.name}: closed-loop rollouts of the {'trained' if run.checkpoint.exists() else 'initial'} "
                 f"policy, evaluation fleet (seed {spec.eval.seed})", fontsize=9, y=0.995)
    fig.tight_layout(rect=(0, 0, 1, top))
    path = run.figures / "trajectories.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------- fleet figure
def fleet_figure(run: RunDir) -> Path | None:
    """Histogram and CDF of every per-vehicle evaluation metric (needs eval.json and eval.csv)."""
    from e2eqp_cli.compare import read_per_vehicle, unit_of

    csv_path = run.eval_json.with_suffix(".csv")
    if not csv_path.exists():
        return None
    plt = _plt()
    v = read_per_vehicle(csv_path)
    skip = {"vehicle", "qp_iterations_mean"}
    metrics = [k for k in v if k not in skip and not k.startswith(("p.", "x0.")) and np.ptp(v[k][np.isfinite(v[k])] if np.isfinite(v[k]).any() else [0]) > 0]
    if not metrics:
        return None
    n = len(metrics)
    fig, axes = plt.subplots(n, 2, figsize=(9, 2.3 * n + 0.6), squeeze=False)
    for r, m in enumerate(metrics):
        a = v[m][np.isfinite(v[m])]
        unit = unit_of(m)
        ax1, ax2 = axes[r]
        ax1.hist(a, bins=min(50, max(10, a.size // 20)), color="C0", alpha=0.8)
        ax1.set_xlabel(_label(m.replace("_", " "), unit), fontsize=8)
        ax1.set_ylabel("rollouts", fontsize=8)
        s = np.sort(a)
        ax2.step(s, np.arange(1, s.size + 1) / s.size, where="post", color="C0")
        for q, ls in ((50, ":"), (95, "--"), (99, "-.")):
            val = np.percentile(a, q)
            ax2.axvline(val, color="C3", ls=ls, lw=0.8, label=f"p{q} = {val:.3g}")
        ax2.axvline(s[-1], color="k", lw=0.8, label=f"max = {s[-1]:.3g}")
        ax2.set_xlabel(_label(m.replace("_", " "), unit), fontsize=8)
        ax2.set_ylabel("fraction ≤ x", fontsize=8)
        ax2.legend(fontsize=6, loc="lower right")
        for a_ in (ax1, ax2):
            a_.grid(alpha=0.3)
    fig.suptitle(f"{run.path.parent.name}: evaluation fleet, {len(v['vehicle'])} rollouts (eval.json + eval.csv)", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.3 / (2.3 * n + 0.6)))
    path = run.figures / "fleet.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------- frequency figure
def frequency_figure(run: RunDir) -> Path | None:
    """σ_max T(e^{jω}) of w → e for the learned gain and the baselines (linear cases only)."""
    from e2eqp_cli.analyze import linear_analysis, sigma_curve

    plt = _plt()
    ls, exp = _load_exp(run)
    lin = linear_analysis(exp)
    if not lin["applicable"]:
        return None
    A, B, Bw = (np.asarray(lin[k]) for k in ("A", "B", "Bw"))
    Qe, Re = np.asarray(lin["Q_e"]), np.asarray(lin["R_e"])
    om = np.concatenate([np.geomspace(1e-3, 0.1, 300), np.linspace(0.1, np.pi, 700)[1:]])
    fig, ax = plt.subplots(figsize=(7, 4.2))
    styles = {"learned": dict(color="C2", lw=2.0), "H2": dict(color="C3", lw=1.2, ls="--"),
              "Hinf": dict(color="C1", lw=1.2, ls="-."), "LMI": dict(color="C0", lw=1.2, ls=":")}
    for k, c in lin["controllers"].items():
        g = sigma_curve(np.asarray(c["K"]), A, B, Bw, Qe, Re, om)
        lab = f"{c['label']}: ‖T‖∞ = {c['hinf_norm']:.4g}, ‖T‖₂ = {c['h2_norm']:.4g}"
        ax.semilogx(om, g, label=lab, **styles.get(k, {}))
    if "Hinf" in lin["controllers"]:
        gm = lin["controllers"]["Hinf"]["gamma_min"]
        ax.axhline(gm, color="k", lw=0.7, ls=":", label=f"γ_min = {gm:.4g} (nominal plant)")
    if "LMI" in lin["controllers"]:
        gc = lin["controllers"]["LMI"]["gamma_cert"]
        ax.axhline(gc, color="C0", lw=0.7, ls="--", label=f"LMI certified γ over the family = {gc:.4g}")
    dt = exp.plant.dt
    ax.set_xlabel(f"ω (rad/sample; dt = {dt:g} s, ω = π is {1 / (2 * dt):g} Hz)")
    ax.set_ylabel(r"$\sigma_{\max}\,T(e^{j\omega})$ of w → e = [Q_e^½ x; R_e^½ u] (e per unit w)", fontsize=8)
    ax.set_xlim(om[0], np.pi)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    sec = ax.secondary_xaxis("top", functions=(lambda w: w / (2 * np.pi * dt), lambda f: f * 2 * np.pi * dt))
    sec.set_xlabel("frequency (Hz)", fontsize=8)
    ax.set_title(f"{ls.spec.name}: closed-loop gain on the nominal plant, learned vs baselines", fontsize=9, pad=24)
    fig.tight_layout()
    path = run.figures / "frequency.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def make_report(target: Path, out_root: Path) -> list[Path]:
    from e2eqp_cli.config import load_spec

    run_dir, spec_path = resolve_target(Path(target), Path(out_root))
    if run_dir is None:
        name = load_spec(spec_path).spec.name
        runs = runs_of(out_root, name)
        if not runs:
            raise SpecError(f"{target}: no runs of `{name}` under {out_root}; train it first (e2eqp train {target})")
        run_dir = runs[-1]
    run = RunDir(run_dir)
    files = [training_curve(run)]
    for f in (trajectories, fleet_figure, frequency_figure):
        p = f(run)
        if p is not None:
            files.append(p)
    return files
