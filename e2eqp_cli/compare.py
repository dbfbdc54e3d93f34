"""`e2eqp compare RUN_OR_EVAL...`: several evaluations side by side.

One table (per metric, with its unit: mean, median, p95, p99, max, min, std for every policy)
and one figure: the empirical CDF of the main metric for every policy, i.e. the fraction of the
fleet whose metric is at most x. For the lander's landing error this is the paper's
landing-fraction-vs-radius figure.

The per-vehicle values come from the CSV that `e2eqp eval` writes beside its JSON
(`eval.csv` / `eval-untrained.csv`, one row per vehicle: index, plant parameters, initial state,
every metric), so the worst vehicle of every policy is named too.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from e2eqp_cli.errors import SpecError

#: physical unit of each evaluation metric (the plant's units for state-valued ones)
METRIC_UNITS = {
    "J": "loss units",
    "qp_iterations_mean": "iterations",
    "input_bound_violation": "input units",
    "diverged": "0/1",
    "saturated_fraction": "fraction of steps",
    "landing_error": "m",
    "touchdown_speed": "m/s",
    "tilt": "rad",
    "final_altitude": "m",
    "final_angle_error": "rad",
    "upright": "0/1",
    "time_to_10cm": "s",
    "steady_state_error": "m",
    "rms_error": "m",
    "control_effort": "input units",
}
#: the metric the CDF shows when none is asked for: the first of these an evaluation has
MAIN_METRICS = ("landing_error", "rms_error", "final_angle_error", "J")
STATS = ("mean", "median", "p95", "p99", "max", "min", "std")


def print_table(console, table) -> None:
    """Print a rich table; to a file or a pipe (no terminal width) at its natural width, so that
    no number is cut to `0.92…` by the 80-column default."""
    if console.is_terminal:
        console.print(table)
        return
    from rich.measure import Measurement

    need = Measurement.get(console, console.options.update(width=10_000), table).maximum
    width = console.width
    console.width = max(width, need)  # print(width=) is capped at the console's width
    try:
        console.print(table)
    finally:
        console.width = width


def unit_of(metric: str) -> str:
    return METRIC_UNITS.get(metric, "")


# --------------------------------------------------------------------------- per-vehicle CSV
def write_per_vehicle(path: Path, per: dict[str, np.ndarray], batch=None, state_names=()) -> Path:
    """One row per vehicle: `vehicle`, the sampled plant parameters `p.<name>`, the initial
    state `x0.<state>`, then every per-rollout metric. Written with the csv module."""
    cols: dict[str, np.ndarray] = {}
    n = None
    if batch is not None:
        n = int(batch.x0.shape[0])
        for k, v in sorted(batch.p.items()):
            a = np.asarray(v.detach().cpu().numpy() if hasattr(v, "detach") else v, dtype=float).reshape(-1)
            cols[f"p.{k}"] = np.broadcast_to(a, (n,)) if a.size == 1 else a
        x0 = np.asarray(batch.x0.detach().cpu().numpy() if hasattr(batch.x0, "detach") else batch.x0)
        for i in range(x0.shape[1]):
            name = state_names[i] if i < len(state_names) else f"x{i}"
            cols[f"x0.{name}"] = x0[:, i]
    for k, v in per.items():
        a = np.asarray(v, dtype=float).reshape(-1)
        if n is None:
            n = a.size
        if a.size != n:  # not a per-vehicle array
            continue
        cols[k] = a
    path = Path(path)
    tmp = Path(str(path) + ".tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["vehicle", *cols])
        for i in range(n or 0):
            w.writerow([i, *(repr(float(c[i])) for c in cols.values())])
    tmp.replace(path)
    return path


def read_per_vehicle(path: Path) -> dict[str, np.ndarray]:
    """Column name -> float array of a per-vehicle CSV."""
    with open(path, newline="") as fh:
        r = csv.reader(fh)
        head = next(r)
        rows = [[float(x) for x in row] for row in r]
    a = np.array(rows, dtype=float).reshape(len(rows), len(head))
    return {h: a[:, j] for j, h in enumerate(head)}


# --------------------------------------------------------------------------------- loading
@dataclass
class Evaluation:
    label: str
    path: Path
    summary: dict
    values: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def fleet(self) -> int:
        return int(self.summary.get("fleet", 0))


def load_evaluation(target: Path, label: str | None = None) -> Evaluation:
    """A run directory (its eval.json) or an eval JSON file, with its per-vehicle CSV."""
    target = Path(target)
    if target.is_dir():
        from e2eqp_cli.runs import RunDir

        path = RunDir(target).eval_json  # its newest evaluation
        if not path.exists():
            raise SpecError(f"{target}: no evaluation in this run directory; run `e2eqp eval {target}` first")
    elif target.is_file():
        path = target
    else:
        raise SpecError(f"{target}: no such run directory or eval JSON file")
    try:
        summary = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SpecError(f"{path}: not an eval JSON file ({exc})") from None
    if not isinstance(summary, dict) or "metrics" not in summary:
        raise SpecError(f"{path}: not an eval JSON file (no `metrics`); give a run directory or the eval.json of `e2eqp eval`")
    csv_path = path.with_suffix(".csv")
    values = read_per_vehicle(csv_path) if csv_path.exists() else {}
    if label is None:
        label = f"{summary.get('name', path.parent.name)}{'' if summary.get('trained', True) else ' (untrained)'}"
    return Evaluation(label=label, path=path, summary=summary, values=values)


def _stats(a: np.ndarray) -> dict:
    a = np.asarray(a, dtype=float)
    fin = a[np.isfinite(a)]
    if fin.size == 0:
        return {k: math.nan for k in STATS} | {"n_nonfinite": int(a.size)}
    return {
        "mean": float(fin.mean()), "median": float(np.median(fin)), "p95": float(np.percentile(fin, 95)),
        "p99": float(np.percentile(fin, 99)), "max": float(fin.max()), "min": float(fin.min()),
        "std": float(fin.std()), "n_nonfinite": int(a.size - fin.size),
    }


def metric_stats(ev: Evaluation, metric: str) -> dict | None:
    """Statistics of a metric: from the per-vehicle values when there are any, else eval.json's."""
    if metric in ev.values:
        st = _stats(ev.values[metric])
        i = int(np.nanargmax(np.where(np.isfinite(ev.values[metric]), ev.values[metric], -np.inf)))
        st["worst_vehicle"] = int(ev.values["vehicle"][i]) if "vehicle" in ev.values else i
        return st
    st = ev.summary["metrics"].get(metric)
    return dict(st) if isinstance(st, dict) else None


# ---------------------------------------------------------------------------------- compare
def compare(targets: list[Path], labels: list[str] | None = None, metric: str | None = None) -> dict:
    """The comparison of several evaluations: {"labels", "metric", "table", "warnings", ...}."""
    if not targets:
        raise SpecError("compare: give at least one run directory or eval JSON file")
    if labels and len(labels) != len(targets):
        raise SpecError(f"compare: --label given {len(labels)} times for {len(targets)} evaluations; give one per evaluation or none")
    evs = [load_evaluation(t, labels[i] if labels else None) for i, t in enumerate(targets)]
    seen: dict[str, int] = {}
    for ev in evs:  # identical labels get a number
        seen[ev.label] = seen.get(ev.label, 0) + 1
        if seen[ev.label] > 1:
            ev.label = f"{ev.label} #{seen[ev.label]}"
    metrics: list[str] = []
    for ev in evs:
        for m in ev.summary["metrics"]:
            if m not in metrics:
                metrics.append(m)
    if metric is None:
        metric = next((m for m in MAIN_METRICS if all(m in ev.summary["metrics"] for ev in evs)), "J")
    elif not any(metric in ev.summary["metrics"] for ev in evs):
        from e2eqp_cli.errors import did_you_mean

        raise SpecError(f"compare --metric: no evaluation has `{metric}`; metrics: {', '.join(metrics)}.{did_you_mean(metric, metrics)}")
    warnings = []
    fleets = {(ev.fleet, ev.summary.get("seed")) for ev in evs}
    if len(fleets) > 1:
        warnings.append("the evaluations are of different fleets (size, seed): "
                        + ", ".join(f"{ev.label}: {ev.fleet}, seed {ev.summary.get('seed')}" for ev in evs)
                        + "; the rows are not paired vehicle by vehicle")
    for ev in evs:
        if not ev.values:
            warnings.append(f"{ev.label}: no per-vehicle CSV beside {ev.path.name} (an older eval): statistics from "
                            "the JSON only, no min/std/worst vehicle, no CDF; rerun `e2eqp eval`")
        n_bad = int(ev.summary.get("failed_rollouts", 0) or 0)
        n_div = int(ev.summary.get("diverged_rollouts", 0) or 0)
        if n_bad or n_div:
            warnings.append(f"{ev.label}: {n_div} of {ev.fleet} rollouts diverged, {n_bad} failed (QP failure or "
                            "non-finite state); their metrics are in the statistics")
    table = {m: {ev.label: metric_stats(ev, m) for ev in evs} for m in metrics}
    fractions = {}
    for ev in evs:
        fr = {k: v for k, v in ev.summary.get("experiment", {}).items() if k.startswith("fraction_within_")}
        if fr:
            fractions[ev.label] = fr
    return {
        "labels": [ev.label for ev in evs], "paths": [str(ev.path) for ev in evs], "metric": metric,
        "unit": unit_of(metric), "metrics": metrics, "table": table, "warnings": warnings,
        "fractions": fractions, "_evs": evs,
    }


def cdf_figure(cmp: dict, path: Path) -> Path:
    """The empirical CDF of the main metric per evaluation (fraction of the fleet ≤ x)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metric, unit = cmp["metric"], cmp["unit"]
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    drawn = 0
    xmax = 0.0
    for i, ev in enumerate(cmp["_evs"]):
        v = ev.values.get(metric)
        if v is None:
            continue
        v = np.sort(v[np.isfinite(v)])
        if v.size == 0:
            continue
        frac = np.arange(1, v.size + 1) / v.size
        st = _stats(v)
        ax.step(np.concatenate([[0.0 if v[0] >= 0 else v[0]], v]), np.concatenate([[0.0], frac]), where="post",
                color=f"C{i}", lw=1.6, label=f"{ev.label} (n = {v.size}; p99 {st['p99']:.3g}, max {st['max']:.3g} {unit})")
        ax.axvline(st["max"], color=f"C{i}", lw=0.7, ls=":")
        xmax = max(xmax, float(v[-1]))
        drawn += 1
    if drawn == 0:
        plt.close(fig)
        raise SpecError(f"compare: no per-vehicle values of `{metric}` to draw (the evals have no CSV); rerun `e2eqp eval`")
    ax.set_xlim(left=min(0.0, ax.get_xlim()[0]), right=xmax * 1.05 if xmax > 0 else None)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel(f"{metric.replace('_', ' ')} ({unit})" if unit else metric.replace("_", " "))
    ax.set_ylabel(f"fraction of the fleet with {metric.replace('_', ' ')} ≤ x")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title("empirical CDF over the evaluation fleet (dotted: each policy's worst vehicle)", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def write_json(cmp: dict, path: Path) -> Path:
    from e2eqp_cli.runs import atomic_write_text

    data = {k: v for k, v in cmp.items() if not k.startswith("_")}
    atomic_write_text(Path(path), json.dumps(data, indent=2, default=float))
    return Path(path)


def render(cmp: dict, console) -> None:
    from rich.markup import escape
    from rich.table import Table

    t = Table(title=escape(f"compare: {', '.join(cmp['labels'])}"), title_justify="left")
    t.add_column(escape("metric [unit]"), no_wrap=True)
    t.add_column("policy", no_wrap=True)
    for k in STATS:
        t.add_column(k, justify="right")
    t.add_column("worst vehicle", justify="right")
    for m in cmp["metrics"]:
        unit = unit_of(m)
        for j, (label, st) in enumerate(cmp["table"][m].items()):
            name = escape(f"{m} [{unit}]" if unit else m) if j == 0 else ""
            label = escape(label)
            if st is None:
                t.add_row(name, label, *(["—"] * (len(STATS) + 1)))
                continue
            t.add_row(name, label, *(f"{st[k]:.4g}" if k in st else "—" for k in STATS),
                      str(st.get("worst_vehicle", "—")))
        t.add_section()
    print_table(console, t)
    for label, fr in cmp["fractions"].items():
        console.print(f"  {label}: " + ", ".join(f"{k.removeprefix('fraction_within_')}: {v:.3f}" for k, v in fr.items()),
                      highlight=False)
    for w in cmp["warnings"]:
        console.print(f"[yellow]warning[/]: {w}", highlight=False, soft_wrap=True)


# ------------------------------------------------------------------------ fleet health checks
#: a rollout diverged when its final deviation exceeds this multiple of its scale (see `diverged`)
DIVERGENCE_FACTOR = 1e3


def diverged(x: np.ndarray, ref: np.ndarray | None = None, factor: float = DIVERGENCE_FACTOR) -> np.ndarray:
    """(B,) bool: rollouts whose state is non-finite, or whose final deviation from the reference
    ‖x_T − r‖∞ exceeds `factor` times its largest deviation over the first 10 % of the horizon.

    x: (T+1, B, nx); ref: (nx,) or None (the origin). Measuring the growth against the rollout's
    own early excursion covers both a dispersed start and a disturbance-driven run from x = r; a
    closed loop with spectral radius ρ grows ~ρ^{0.9 T}, so ρ ≳ 1 + 7/T is caught."""
    x = np.asarray(x, dtype=float)
    r = np.zeros(x.shape[2]) if ref is None else np.asarray(ref, dtype=float).reshape(-1)[: x.shape[2]]
    with np.errstate(invalid="ignore", over="ignore"):
        dev = np.abs(x - r).max(axis=2)  # (T+1, B)
        bad = ~np.isfinite(dev).all(axis=0)
        n_early = max(1, int(np.ceil(0.1 * (dev.shape[0] - 1)))) + 1
        early = np.where(np.isfinite(dev[:n_early]), dev[:n_early], np.inf).max(axis=0)
        return bad | (dev[-1] > factor * np.maximum(early, 1e-300))


def saturated_fraction(u: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """(B,) fraction of the steps at which some input is at (or beyond) a bound; u (T, B, nu)."""
    u = np.asarray(u, dtype=float)
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    span = np.where(np.isfinite(hi - lo), hi - lo, 1.0)
    at = (u >= hi - tol * span) | (u <= lo + tol * span)
    return at.any(axis=2).mean(axis=0)
