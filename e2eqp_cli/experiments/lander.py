"""§IV-A: lunar lander with fuel slosh, nominal vs domain-randomized MPC tuning, 1000-vehicle fleet.

Two MPCs on the rigid body (y, z, φ and rates; the slosh ψ is neither modelled nor observed) share
architecture, horizon N and hard input constraints (thrust, gimbal); they differ only in the slosh
parameters their Q, R, P were trained on: fixed at nominal (`lander_nominal`) or drawn from a
distribution of slosh mass, pendulum length and damping ratio (`lander_dr`). Both are evaluated
on the same seeded fleet, dispersed in initial state and in slosh parameters (wider than the DR
training dispersion). The paper's claim: the DR controller's worst landing error is under a third
of the nominal controller's.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

NAME = "lander"
TITLE = "Lunar lander with fuel slosh: nominal vs domain-randomized MPC (§IV-A)"

SPECS = {"nominal": "lander_nominal.yaml", "dr": "lander_dr.yaml"}
QUICK_TRAIN = ["train.iterations=2", "train.plants=8", "train.rollouts=1", "log.every=1"]
QUICK_FLEET = 200
PAPER_RATIO = 1.0 / 3.0


def fraction_within(errors: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Fraction of the fleet with landing error ≤ r, for each r: errors (F,), radii (R,) -> (R,)."""
    e = np.sort(np.asarray(errors, dtype=np.float64))
    return np.searchsorted(e, np.asarray(radii, dtype=np.float64), side="right") / e.size


def worst_ratio(err_dr: np.ndarray, err_nom: np.ndarray) -> float:
    """max landing error of DR / max landing error of nominal over the same fleet."""
    return float(np.max(err_dr) / np.max(err_nom))


def nominal_slosh_counterfactual(run: Path, fleet: int) -> tuple[np.ndarray, np.ndarray]:
    """Landing errors of a trained run on its evaluation fleet, and on the SAME fleet (same initial
    states, seed `eval.seed`) with every randomized plant parameter reset to its nominal value:
    (F,), (F,). Their gap is the part of the landing error that the slosh dispersion causes; the
    counterfactual alone is the initial-condition (transient) floor of that controller."""
    import dataclasses

    import torch

    from e2eqp_cli.evaluate import evaluate_experiment, landing_metrics
    from e2eqp_cli.experiment import build_experiment
    from e2eqp_cli.rollout import rollout
    from e2eqp_cli.runs import RunDir
    from e2eqp_cli.spec import load_spec

    rd = RunDir(Path(run))
    ls = load_spec(rd.resolved)
    exp = build_experiment(ls)
    if rd.checkpoint.exists():
        exp.load_state_dict(torch.load(rd.checkpoint, weights_only=True)["model"])
    spec = ls.spec
    traj, _, batch = evaluate_experiment(exp, fleet=fleet, seed=spec.eval.seed)
    nominal = {k: torch.full_like(v, float(getattr(exp.plant.params, k))) for k, v in batch.p.items()}
    with torch.no_grad():
        traj0 = rollout(exp.plant, exp.policy, exp.estimator, dataclasses.replace(batch, p=nominal), traj.u.shape[0])
    err = landing_metrics(exp, traj, spec)[0]["landing_error"]
    err0 = landing_metrics(exp, traj0, spec)[0]["landing_error"]
    return np.asarray(err, dtype=np.float64), np.asarray(err0, dtype=np.float64)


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


def _evaluate(ctx, run: Path, fleet: int, label: str):
    from e2eqp_cli.evaluate import run_evaluation

    t0 = time.perf_counter()
    res = run_evaluation(run, ctx.runs, fleet=fleet)
    ctx.stages[f"eval {label}"] = time.perf_counter() - t0
    return res


def reproduce(ctx) -> dict:
    train_over = QUICK_TRAIN if ctx.quick else []
    fleet = QUICK_FLEET if ctx.quick else 1000
    res, runs = {}, {}
    for key, spec in SPECS.items():
        runs[key] = ctx.train(spec, train_over, label=f"lander_{key}")
        res[key] = _evaluate(ctx, runs[key], fleet, f"lander_{key}")
    err = {k: r.per_rollout["landing_error"] for k, r in res.items()}
    fig = plot_landing(err, Path(ctx.out_dir) / "figures" / "lander_landing_radius.png",
                       f"lunar lander with slosh, same fleet of {fleet} (seed {res['nominal'].summary['seed']})")
    ratio = worst_ratio(err["dr"], err["nominal"])
    # Why the ratio is what it is: the same fleet flown with the slosh parameters at nominal.
    t0 = time.perf_counter()
    cf = {k: nominal_slosh_counterfactual(runs[k], fleet) for k in SPECS}
    ctx.stages["lander slosh counterfactual"] = time.perf_counter() - t0
    floor = {k: float(np.max(cf[k][1])) for k in cf}
    worst = {k: int(np.argmax(cf[k][0])) for k in cf}
    why = (f"same fleet with slosh at nominal: max nominal {floor['nominal']:.3g} m, DR {floor['dr']:.3g} m "
           f"(slosh dispersion multiplies the worst error by {np.max(err['nominal']) / floor['nominal']:.3g} "
           f"vs {np.max(err['dr']) / floor['dr']:.3g}); worst vehicle with slosh at nominal: nominal "
           f"{cf['nominal'][0][worst['nominal']]:.3g} -> {cf['nominal'][1][worst['nominal']]:.3g} m, "
           f"DR {cf['dr'][0][worst['dr']]:.3g} -> {cf['dr'][1][worst['dr']]:.3g} m")
    s = {k: r.summary for k, r in res.items()}
    held = {k: s[k]["experiment"].get("constraints_held_fraction") for k in s}
    claims = [
        {
            "claim": "DR controller's worst landing error is under a third of the nominal controller's",
            "paper": "max_DR / max_nominal < 1/3",
            "measured": f"max_DR / max_nominal = {ratio:.3g} ({np.max(err['dr']):.3g} m vs {np.max(err['nominal']):.3g} m, fleet {fleet}); {why}",
            "holds": bool(ratio < PAPER_RATIO),
        },
        {
            "claim": "thrust and gimbal bounds hold in every rollout (hard QP constraints)",
            "paper": "constraints respected",
            "measured": f"fraction of vehicles within bounds: nominal {held['nominal']}, DR {held['dr']}",
            "holds": bool(held["nominal"] == 1.0 and held["dr"] == 1.0),
        },
        {
            "claim": f"the {fleet}-vehicle fleet evaluation (one QP batch of {fleet} per step) takes well under a minute",
            "paper": "—",
            "measured": f"rollout wall time nominal {s['nominal']['wall_s']:.1f} s, DR {s['dr']['wall_s']:.1f} s",
            "holds": bool(max(s["nominal"]["wall_s"], s["dr"]["wall_s"]) < 60.0),
        },
    ]
    rows = ["| controller | median | p95 | p99 | max | touchdown speed max (m/s) | tilt max (rad) | QP status |", "|---|---|---|---|---|---|---|---|"]
    for k in ("nominal", "dr"):
        m = s[k]["metrics"]
        le = m["landing_error"]
        rows.append(f"| {k} | {le['median']:.3g} | {le['p95']:.3g} | {le['p99']:.3g} | {le['max']:.3g} | "
                    f"{m['touchdown_speed']['max']:.3g} | {m['tilt']['max']:.3g} | {s[k]['qp_status_counts']} |")
    notes = (
        "Scenario: terminal descent of a reusable lunar lander (dry 1000 kg + 1000 kg sloshing propellant) "
        "from 30–50 m altitude, ±20 m off target, ±2 m/s lateral and 1–3 m/s descent speed, ±0.05 rad tilt, "
        "landing at the final time T = 20 s. Fleet: slosh mass U[500, 1500] kg, pendulum length "
        "U[0.15, 1.2] m, damping ratio U[0, 0.25] (DR training: U[700, 1300], U[0.25, 1.0], U[0.01, 0.15]). "
        "Landing errors (m) on the same seeded fleet:\n\n" + "\n".join(rows)
        + ("\n\nQuick budget: 2 training iterations, fleet 200; the ratio is not the paper-scale one." if ctx.quick else "")
    )
    return {"figures": [fig], "claims": claims, "notes": notes}
