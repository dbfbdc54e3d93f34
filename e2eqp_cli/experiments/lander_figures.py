"""The lander experiment's figures (`experiments/lander.py`): landing error and touchdown speed
over the fleet, training and validation curves; and the tables of its notes. Re-exported by
`experiments.lander`."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def fraction_within(errors: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Fraction of the fleet with landing error ≤ r, for each r: errors (F,), radii (R,) -> (R,)."""
    e = np.sort(np.asarray(errors, dtype=np.float64))
    return np.searchsorted(e, np.asarray(radii, dtype=np.float64), side="right") / e.size


def plot_validation(curves: dict[str, list[dict]], path: Path, budget: int | None = None) -> Path:
    """The validation curves of `validation_curve`: loss on the fixed batch (left), worst and p99
    landing error on the fixed fleet (right), per controller; the chosen budget as a vertical line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from e2eqp_cli.experiments.lander import VAL_FLEET, VAL_PLANTS

    colors = {"nominal": "tab:red", "DR": "tab:blue", "DR, total mass dispersed": "tab:green"}
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.6))
    for k, rows in curves.items():
        it = [r["iteration"] for r in rows]
        axes[0].plot(it, [r["val_loss"] for r in rows], "o-", ms=3, color=colors.get(k), label=k)
        axes[1].plot(it, [r["fleet_max"] for r in rows], "o-", ms=3, color=colors.get(k), label=f"{k}: max")
        axes[1].plot(it, [r["fleet_p99"] for r in rows], "s--", ms=2, color=colors.get(k), alpha=0.6, label=f"{k}: p99")
    axes[0].set_ylabel(f"loss on a fixed batch ({VAL_PLANTS} plants, own training distribution)", fontsize=7)
    axes[1].set_ylabel(f"landing error on a fixed fleet of {VAL_FLEET} (m)", fontsize=7)
    for ax in axes:
        ax.set_yscale("log")
        ax.set_xlabel("training iterations")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=6)
        if budget:
            ax.axvline(budget, color="k", ls=":", lw=1)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def plot_landing(errors: dict[str, np.ndarray], path: Path, title: str = "") -> Path:
    """Fraction of the fleet within radius r (log r), one curve per controller, with an inset on
    the upper tail (the last 5 % of the fleet up to the largest error)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"nominal": "tab:red", "dr": "tab:blue"}
    labels = {"nominal": "nominal (fixed slosh model)", "dr": "domain randomized"}
    allv = np.concatenate([np.asarray(v) for v in errors.values()])
    lo = max(float(np.min(allv[allv > 0])) if np.any(allv > 0) else 1e-3, 1e-4)
    hi = float(np.max(allv))
    r = np.geomspace(lo * 0.8, hi * 1.25, 400)
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for k, e in errors.items():
        ax.plot(r, 100 * fraction_within(e, r), color=colors.get(k), label=f"{labels.get(k, k)} (max {np.max(e):.3g} m)")
    ax.set_xscale("log")
    ax.set_xlabel("landing radius r (m)")
    ax.set_ylabel("vehicles landing within r (%)")
    ax.set_ylim(0, 101)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    ins = ax.inset_axes([0.08, 0.45, 0.4, 0.42])
    p95 = min(float(np.percentile(e, 95)) for e in errors.values())
    rt = np.linspace(p95, hi * 1.05, 400)
    for k, e in errors.items():
        ins.plot(rt, 100 * fraction_within(e, rt), color=colors.get(k))
        ins.axvline(float(np.max(e)), color=colors.get(k), ls=":", lw=1)
    ins.set_ylim(95, 100.2)
    ins.set_title("upper tail", fontsize=7)
    ins.tick_params(labelsize=6)
    ins.grid(True, alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def plot_touchdown_speed(per: dict[str, dict[str, np.ndarray]], path: Path, title: str = "") -> Path:
    """Distribution (histogram) of the touchdown speed and of its vertical part, one colour per controller."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"nominal": "tab:red", "dr": "tab:blue"}
    fig, axes = plt.subplots(1, 2, figsize=(8.0, 3.4))
    for ax, key, lab in ((axes[0], "touchdown_speed", "touchdown speed |v| (m/s)"),
                         (axes[1], "touchdown_vertical_speed", "descent rate at touchdown (m/s)")):
        allv = np.concatenate([m[key] for m in per.values()])
        bins = np.linspace(min(0.0, float(allv.min())), float(allv.max()) * 1.02 + 1e-9, 40)
        for k, m in per.items():
            ax.hist(m[key], bins=bins, histtype="step", lw=1.5, color=colors.get(k),
                    label=f"{k} (median {np.median(m[key]):.2f}, max {np.max(m[key]):.2f})")
        ax.set_xlabel(lab)
        ax.set_ylabel("vehicles")
        ax.legend(fontsize=7)
        ax.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def plot_training(curves: dict[str, list[dict]], path: Path, window: int = 10) -> Path:
    """Training loss per iteration (thin) and its running mean over `window` iterations (thick)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    colors = ["tab:red", "tab:blue", "tab:green", "tab:purple"]
    for c, (k, rows) in zip(colors, curves.items()):
        rows = [r for r in rows if "loss" in r and r.get("skipped") is None]
        it = np.array([r["iteration"] for r in rows])
        L = np.array([r["loss"] for r in rows])
        ax.plot(it, L, color=c, alpha=0.3, lw=0.8, label=None if L.size >= window else k)
        if L.size >= window:
            ax.plot(it[window - 1:], np.convolve(L, np.ones(window) / window, "valid"), color=c, lw=2, label=k)
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("training loss (mean over the batch)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def tables(m: dict) -> tuple[list[str], list[str], list[str]]:
    """The notes' tables (markdown rows) of `experiments.lander`: touchdown metrics, the old fixed-time
    metric, where the tails come from."""
    from e2eqp_cli.experiments.lander import SPECS, _g

    res, old, cf, err, fleet = m["res"], m["old"], m["cf"], m["err"], m["fleet"]
    s = {k: r.summary for k, r in res.items()}
    cols = ("landing_error", "touchdown_speed", "touchdown_vertical_speed", "touchdown_horizontal_speed",
            "touchdown_tilt", "touchdown_tilt_rate", "touchdown_time", "peak_tilt")
    rows = ["| controller | metric | mean | median | p95 | p99 | max |", "|---|---|---|---|---|---|---|"]
    for k in SPECS:
        for c in cols:
            m = s[k]["metrics"][c]
            rows.append(f"| {k} | {c} | {_g(m['mean'])} | {_g(m['median'])} | {_g(m['p95'])} | {_g(m['p99'])} | {_g(m['max'])} |")
    oldrows = ["| controller | max miss at T (free flight) | CoM altitude at T: min … max (m) | below the pad at T | footpad > 1 m off the pad at T |",
               "|---|---|---|---|---|"]
    for k in SPECS:
        o = old[k]
        oldrows.append(f"| {k} | {_g(o['miss_at_T'].max())} m | {_g(o['z_T'].min())} … {_g(o['z_T'].max())} | "
                       f"{np.mean(o['contact_height_T'] < 0):.1%} | {np.mean(np.abs(o['contact_height_T']) > 1):.1%} |")
    tail = [r"| controller | its worst 1 % of the fleet: mean error (m) | same vehicles, slosh at nominal (m) | their m_f (kg) | l₃ (m) | ζ | \|y₀\| (m) | fleet median m_f, l₃, ζ, \|y₀\| |",
            "|---|---|---|---|---|---|---|---|"]
    for k in SPECS:
        c = cf[k]
        top = np.argsort(err[k])[-max(1, fleet // 100):]
        med = lambda a: float(np.median(a))  # noqa: E731
        tail.append(f"| {k} | {_g(err[k][top].mean())} | {_g(c['landing_error'][top].mean())} | {med(c['p_slosh_mass'][top]):.0f} | "
                    f"{med(c['p_slosh_length'][top]):.2f} | {med(c['p_slosh_damping_ratio'][top]):.3f} | {med(np.abs(c['x0_y'][top])):.1f} | "
                    f"{med(c['p_slosh_mass']):.0f}, {med(c['p_slosh_length']):.2f}, {med(c['p_slosh_damping_ratio']):.3f}, {med(np.abs(c['x0_y'])):.1f} |")
    return rows, oldrows, tail
