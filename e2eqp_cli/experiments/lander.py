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

from e2eqp_cli.experiments.lander_figures import (  # noqa: F401 - re-exported
    fraction_within,
    plot_landing,
    plot_touchdown_speed,
    plot_training,
    plot_validation,
    tables,
)

NAME = "lander"
TITLE = "Lunar lander with fuel slosh: nominal vs domain-randomized MPC (§IV-A)"

SPECS = {"nominal": "lander_nominal.yaml", "dr": "lander_dr.yaml"}
QUICK_TRAIN = ["train.iterations=2", "train.plants=8", "train.rollouts=1", "log.every=1"]
QUICK_FLEET = 200
PAPER_RATIO = 1.0 / 3.0
EXTRA_FLEET_SEEDS = (1, 2, 3, 4, 5, 6, 7)  # besides eval.seed: the worst case over 1000 vehicles moves by ±30 % between fleets
TOTAL_MASS_VARIANT = ["plant.params.fixed_total_mass=false"]
# convergence is judged on fixed data (validation_curve): a held-out batch and a small fixed fleet
VAL_PLANTS, VAL_SEED, VAL_FLEET, VAL_FLEET_SEED, VAL_EVERY = 64, 99, 200, 7, 10


def worst_ratio(err_dr: np.ndarray, err_nom: np.ndarray) -> float:
    """max landing error of DR / max landing error of nominal over the same fleet."""
    return float(np.max(err_dr) / np.max(err_nom))


def fleet_metrics(run: Path, fleet: int, seed: int, overrides: list[str] | None = None,
                  slosh_nominal: bool = False) -> dict[str, np.ndarray]:
    """Per-vehicle landing metrics of a trained run on the fleet of `seed` (the spec's `eval`
    dispersion), without writing eval.json: name -> (F,). `overrides` change the resolved spec
    (e.g. the plant's mass model); `slosh_nominal` flies the SAME fleet (same initial states) with
    every randomized plant parameter at its nominal value (the counterfactual)."""
    import dataclasses

    import torch

    from e2eqp_cli.assemble import load_trained
    from e2eqp_cli.evaluate import evaluate_experiment, landing_metrics
    from e2eqp_cli.rollout import rollout

    ls, exp = load_trained(run, overrides)  # the checkpoint's θ, weights_only
    traj, _, batch = evaluate_experiment(exp, fleet=fleet, seed=seed)
    if slosh_nominal:
        nominal = {k: torch.full_like(v, float(getattr(exp.plant.params, k))) for k, v in batch.p.items()}
        with torch.no_grad():
            traj = rollout(exp.plant, exp.policy, exp.estimator, dataclasses.replace(batch, p=nominal), traj.u.shape[0])
    per = landing_metrics(exp, traj, ls.spec)[0]
    per.update({f"p_{k}": v.detach().cpu().numpy() for k, v in batch.p.items()})
    per.update({"x0_y": batch.x0[:, 0].cpu().numpy(), "x0_z": batch.x0[:, 1].cpu().numpy(), "x0_y_dot": batch.x0[:, 4].cpu().numpy()})
    return per


def theta_history(run: Path) -> dict[int, dict[str, list]]:
    """θ after each number of training iterations of a run: {i: {name: flat values}}. Row i of
    metrics.jsonl holds θ before step i (= after i steps); the checkpoint holds θ after the last."""
    from e2eqp_cli.assemble import load_checkpoint
    from e2eqp_cli.runs import RunDir

    rd = RunDir(Path(run))
    out = {int(r["iteration"]): r["params"] for r in rd.read_metrics() if "params" in r and "iteration" in r}
    if rd.checkpoint.exists():
        ck = load_checkpoint(rd.checkpoint)  # weights_only
        out[int(ck["iteration"])] = {k: v.reshape(-1).tolist() for k, v in ck["params"].items()}
    return out


def validation_curve(run: Path, iterations: list[int], *, plants: int = VAL_PLANTS, seed: int = VAL_SEED,
                     fleet: int = VAL_FLEET, fleet_seed: int = VAL_FLEET_SEED) -> list[dict]:
    """Convergence on FIXED data, not the training batch: for each iteration count i in
    `iterations` (that the run reached), θ after i steps scored on (1) the training loss over one
    fixed batch of `plants` plants drawn from the run's own training distribution with `seed`
    (held out: training draws its batches from the generator of `spec.seed`), and (2) the
    touchdown landing error over a fixed fleet of `fleet` vehicles of the evaluation dispersion
    (`fleet_seed`). Rows {iteration, val_loss, fleet_mean, fleet_p99, fleet_max}."""
    import torch

    from e2eqp_cli.assemble import load_trained
    from e2eqp_cli.evaluate import evaluate_experiment, landing_metrics
    from e2eqp_cli.objective import batch_loss
    from e2eqp_cli.sampling import rollouts_per_plant, sample_batch

    ls, exp = load_trained(run)
    hist = theta_history(run)
    params = exp.parameters()
    T = ls.spec.objective.horizon
    batch = sample_batch(ls.spec, exp.plant, n_plants=plants, n_rollouts=rollouts_per_plant(ls.spec), T=T,
                         gen=torch.Generator().manual_seed(seed), dtype=exp.dtype)
    rows = []
    for i in iterations:
        if i not in hist:
            continue
        with torch.no_grad():
            for k, v in hist[i].items():
                params[k].copy_(torch.as_tensor(v, dtype=params[k].dtype).reshape(params[k].shape))
            L = float(batch_loss(exp, batch, T)[0])
            traj, _, _ = evaluate_experiment(exp, fleet=fleet, seed=fleet_seed)
        e = np.asarray(landing_metrics(exp, traj, ls.spec)[0]["landing_error"], dtype=np.float64)
        rows.append({"iteration": int(i), "val_loss": L, "fleet_mean": float(e.mean()),
                     "fleet_p99": float(np.percentile(e, 99)), "fleet_max": float(e.max())})
    return rows


def free_flight_miss(run: Path, fleet: int, seed: int) -> dict[str, np.ndarray]:
    """The metric this experiment reported before the plant had a ground: |y(T)| at the fixed final
    time on the free-flight plant (ground_contact: false), with the CoM altitude at T beside it."""
    from e2eqp_cli.assemble import load_trained
    from e2eqp_cli.evaluate import evaluate_experiment

    _, exp = load_trained(run, ["plant.params.ground_contact=false", "objective.loss={kind: quadratic}"])
    traj, _, _ = evaluate_experiment(exp, fleet=fleet, seed=seed)
    xT = traj.x[-1].cpu().numpy()
    return {"miss_at_T": np.abs(xT[:, 0]), "z_T": xT[:, 1], "contact_height_T": exp.plant.contact_height(traj.x[-1]).cpu().numpy()}


def nominal_slosh_counterfactual(run: Path, fleet: int) -> tuple[np.ndarray, np.ndarray]:
    """Landing errors (at touchdown) of a trained run on its evaluation fleet, and on the SAME fleet
    (same initial states, seed `eval.seed`) with every randomized plant parameter reset to its
    nominal value: (F,), (F,). Their gap is the part of the landing error that the slosh dispersion
    causes; the counterfactual alone is the initial-condition (transient) floor of that controller."""
    from e2eqp_cli.config import load_spec
    from e2eqp_cli.runs import RunDir

    seed = load_spec(RunDir(Path(run)).resolved).spec.eval.seed
    e = fleet_metrics(run, fleet, seed)["landing_error"]
    e0 = fleet_metrics(run, fleet, seed, slosh_nominal=True)["landing_error"]
    return np.asarray(e, dtype=np.float64), np.asarray(e0, dtype=np.float64)


def plateau(rows: list[dict], window: int = 20) -> dict:
    """Relative change of the mean training loss between the last two windows of `window` iterations."""
    L = np.array([r["loss"] for r in rows if "loss" in r and r.get("skipped") is None])
    if L.size < 2 * window:
        return {"iterations": int(L.size), "last": float(L[-window:].mean()) if L.size else float("nan"), "change": float("nan")}
    a, b = L[-2 * window:-window].mean(), L[-window:].mean()
    return {"iterations": int(L.size), "last": float(b), "change": float((b - a) / a)}


def _evaluate(ctx, run: Path, fleet: int, label: str):
    from e2eqp_cli.evaluate import run_evaluation

    t0 = time.perf_counter()
    res = run_evaluation(run, ctx.runs, fleet=fleet)
    ctx.stages[f"eval {label}"] = time.perf_counter() - t0
    ctx.summaries[label] = res.summary
    return res


def _timed(ctx, label, fn, *a, **k):
    t0 = time.perf_counter()
    out = fn(*a, **k)
    ctx.stages[label] = ctx.stages.get(label, 0.0) + time.perf_counter() - t0
    return out


def _g(x: float) -> str:
    return f"{x:.3g}"


def reproduce(ctx) -> dict:
    """Train the nominal, DR and DR total-mass controllers, measure them on the same seeded fleets,
    then the claims, the notes and the figures."""
    m = _budget(ctx)
    m["runs"] = _train(ctx, m)
    m.update(_measure(ctx, m))
    m.update(_measure_variants(ctx, m))
    figs = _figures(m)
    return {"figures": figs, "claims": _claims(m), "notes": _notes(ctx, m)}


def _budget(ctx) -> dict:
    train_over = QUICK_TRAIN if ctx.quick else []
    fleet = QUICK_FLEET if ctx.quick else 1000
    extra_seeds = EXTRA_FLEET_SEEDS[:1] if ctx.quick else EXTRA_FLEET_SEEDS
    out = Path(ctx.out_dir) / "figures"
    return {"train_over": train_over, "fleet": fleet, "extra_seeds": extra_seeds, "out": out}


def _train(ctx, m: dict) -> dict[str, Path]:
    train_over = m["train_over"]
    runs = {k: ctx.train(spec, train_over, label=f"lander_{k}") for k, spec in SPECS.items()}
    # the total-mass variant: only DR's training sees it (the nominal controller trains at the nominal
    # slosh mass, where both mass models are the same plant, bit for bit), so its run is reused
    runs["dr_total"] = ctx.train(SPECS["dr"], train_over + TOTAL_MASS_VARIANT, label="lander_dr_total_mass")
    return runs


def _measure(ctx, m: dict) -> dict:
    """The main fleet of each controller, training and validation curves, the extra fleet seeds."""
    from e2eqp_cli.runs import RunDir

    runs, fleet, extra_seeds, train_over = m["runs"], m["fleet"], m["extra_seeds"], m["train_over"]
    res = {k: _evaluate(ctx, runs[k], fleet, f"lander_{k}") for k in SPECS}
    per = {k: r.per_rollout for k, r in res.items()}
    seed0 = res["nominal"].summary["seed"]
    err = {k: per[k]["landing_error"] for k in SPECS}
    ratio = worst_ratio(err["dr"], err["nominal"])
    curves = {k: RunDir(runs[k]).read_metrics() for k in runs}
    # convergence on fixed data (a held-out batch, a small fixed fleet), not the noisy training batch
    n_it = ctx.load(SPECS["dr"], train_over).spec.train.iterations
    val_its = sorted({*range(0, n_it + 1, 1 if ctx.quick else VAL_EVERY), n_it})
    vk = {"plants": 4, "fleet": 20} if ctx.quick else {}
    val = {k: _timed(ctx, "lander validation curves", validation_curve, runs[k], val_its, **vk) for k in runs}
    # more fleets: the worst case over 1000 vehicles is decided by a handful of them
    seeds = [seed0, *extra_seeds]
    by_seed = {seed0: err}
    for sd in extra_seeds:
        by_seed[sd] = {k: _timed(ctx, "lander extra fleet seeds", fleet_metrics, runs[k], fleet, sd)["landing_error"] for k in SPECS}
    seed_ratios = {sd: worst_ratio(e["dr"], e["nominal"]) for sd, e in by_seed.items()}
    pooled = {k: np.concatenate([by_seed[sd][k] for sd in seeds]) for k in SPECS}
    pooled_ratio = worst_ratio(pooled["dr"], pooled["nominal"])
    return {"res": res, "per": per, "seed0": seed0, "err": err, "ratio": ratio, "curves": curves, "n_it": n_it, "vk": vk, "val": val, "seeds": seeds, "seed_ratios": seed_ratios, "pooled": pooled, "pooled_ratio": pooled_ratio}


def _measure_variants(ctx, m: dict) -> dict:
    """The total-mass variant over the same fleet seeds, the slosh-at-nominal counterfactual, and the
    old fixed-time metric on the free-flight plant."""
    runs, fleet, extra_seeds, seed0 = m["runs"], m["fleet"], m["extra_seeds"], m["seed0"]
    # the other mass model on the same fleet: total mass dispersed with the slosh mass
    var = {"nominal": _timed(ctx, "lander total-mass variant", fleet_metrics, runs["nominal"], fleet, seed0, TOTAL_MASS_VARIANT),
           "dr": _timed(ctx, "lander total-mass variant", fleet_metrics, runs["dr_total"], fleet, seed0, TOTAL_MASS_VARIANT)}
    var_err = {k: v["landing_error"] for k, v in var.items()}
    var_ratio = worst_ratio(var_err["dr"], var_err["nominal"])
    var_by_seed = {seed0: var_err}
    for sd in extra_seeds:  # the variant over the same fleet seeds as the main claim
        var_by_seed[sd] = {k: _timed(ctx, "lander total-mass variant", fleet_metrics, runs[r], fleet, sd, TOTAL_MASS_VARIANT)["landing_error"]
                           for k, r in (("nominal", "nominal"), ("dr", "dr_total"))}
    var_seed_ratios = [worst_ratio(e["dr"], e["nominal"]) for e in var_by_seed.values()]
    var_pooled = {k: np.concatenate([e[k] for e in var_by_seed.values()]) for k in SPECS}
    var_pooled_ratio = worst_ratio(var_pooled["dr"], var_pooled["nominal"])
    # where each tail comes from: the same fleet with the slosh parameters at nominal
    cf = {k: _timed(ctx, "lander slosh counterfactual", fleet_metrics, runs[k], fleet, seed0, slosh_nominal=True) for k in SPECS}
    # the metric reported before the plant had a ground, and why it was replaced
    old = {k: _timed(ctx, "lander old fixed-time metric", free_flight_miss, runs[k], fleet, seed0) for k in SPECS}
    old_ratio = worst_ratio(old["dr"]["miss_at_T"], old["nominal"]["miss_at_T"])

    return {"var_err": var_err, "var_ratio": var_ratio, "var_seed_ratios": var_seed_ratios, "var_pooled": var_pooled, "var_pooled_ratio": var_pooled_ratio, "cf": cf, "old": old, "old_ratio": old_ratio}


def _figures(m: dict) -> list[Path]:
    fleet, out, per, seed0, err, curves, val, n_it, var_err = m["fleet"], m["out"], m["per"], m["seed0"], m["err"], m["curves"], m["val"], m["n_it"], m["var_err"]
    figs = [plot_landing(err, out / "lander_landing_radius.png",
                         f"lunar lander with slosh: landing error at touchdown, same fleet of {fleet} (seed {seed0})")]
    figs.append(plot_touchdown_speed({k: per[k] for k in SPECS}, out / "lander_touchdown_speed.png",
                                     f"touchdown speed, same fleet of {fleet} (seed {seed0})"))
    figs.append(plot_training({"nominal": curves["nominal"], "DR": curves["dr"], "DR, total mass dispersed": curves["dr_total"]},
                              out / "lander_training.png"))
    figs.append(plot_validation({"nominal": val["nominal"], "DR": val["dr"], "DR, total mass dispersed": val["dr_total"]},
                                out / "lander_validation.png", budget=n_it))
    figs.append(plot_landing(var_err, out / "lander_landing_radius_total_mass.png",
                             f"variant: total mass dispersed with the slosh mass (±25 %), fleet {fleet} (seed {seed0})"))
    return figs


def _claims(m: dict) -> list[dict]:
    res, per, err, cf, fleet, seed0, ratio, seeds, pooled_ratio, pooled, seed_ratios, var_ratio, var_err, var_pooled_ratio, var_pooled, var_seed_ratios = m["res"], m["per"], m["err"], m["cf"], m["fleet"], m["seed0"], m["ratio"], m["seeds"], m["pooled_ratio"], m["pooled"], m["seed_ratios"], m["var_ratio"], m["var_err"], m["var_pooled_ratio"], m["var_pooled"], m["var_seed_ratios"]
    s = {k: r.summary for k, r in res.items()}
    held = {k: s[k]["experiment"].get("constraints_held_fraction") for k in SPECS}
    landed = {k: float(np.mean(per[k]["landed"])) for k in SPECS}

    def worst_txt(k):
        i = int(np.argmax(err[k]))
        pk = {n[2:]: float(v[i]) for n, v in cf[k].items() if n.startswith("p_")}  # the fleet's draw of vehicle i
        return (f"{err[k][i]:.3g} m → {cf[k]['landing_error'][i]:.3g} m with slosh at nominal "
                f"(m_f {pk.get('slosh_mass', float('nan')):.0f} kg, l₃ {pk.get('slosh_length', float('nan')):.2f} m, "
                f"ζ {pk.get('slosh_damping_ratio', float('nan')):.3f})")

    why = (f"same fleet with slosh at nominal: max nominal {_g(cf['nominal']['landing_error'].max())} m, DR "
           f"{_g(cf['dr']['landing_error'].max())} m (the slosh dispersion multiplies the worst error by "
           f"{_g(err['nominal'].max() / cf['nominal']['landing_error'].max())} vs {_g(err['dr'].max() / cf['dr']['landing_error'].max())}); "
           f"worst vehicle: nominal {worst_txt('nominal')}, DR {worst_txt('dr')}")
    claims = [
        {
            "claim": "DR controller's worst landing error (at touchdown) is under a third of the nominal controller's",
            "paper": "max_DR / max_nominal < 1/3",
            "measured": (f"max_DR / max_nominal = {ratio:.3g} ({_g(err['dr'].max())} m vs {_g(err['nominal'].max())} m, fleet {fleet}, "
                         f"seed {seed0}); pooled over fleet seeds {', '.join(map(str, seeds))} ({len(seeds) * fleet} vehicles): "
                         f"{pooled_ratio:.3g} ({_g(pooled['dr'].max())} m vs {_g(pooled['nominal'].max())} m); per seed "
                         + ", ".join(f"{r:.3g}" for r in seed_ratios.values()) + f"; {why}"),
            "holds": bool(ratio < PAPER_RATIO and pooled_ratio < PAPER_RATIO),
        },
        {
            "claim": "the same, with the total mass dispersed by the slosh-mass draw (dry mass fixed; the MPC assumes 2000 kg)",
            "paper": "max_DR / max_nominal < 1/3",
            "measured": (f"max_DR / max_nominal = {var_ratio:.3g} ({_g(var_err['dr'].max())} m vs {_g(var_err['nominal'].max())} m, "
                         f"fleet {fleet}, seed {seed0}; DR retrained on this mass model); pooled over fleet seeds "
                         f"{', '.join(map(str, seeds))}: {var_pooled_ratio:.3g} ({_g(var_pooled['dr'].max())} m vs "
                         f"{_g(var_pooled['nominal'].max())} m); per seed " + ", ".join(f"{r:.3g}" for r in var_seed_ratios)),
            "holds": bool(var_ratio < PAPER_RATIO and var_pooled_ratio < PAPER_RATIO),
        },
        {
            "claim": "every vehicle touches down within T = 20 s",
            "paper": "—",
            "measured": f"landed fraction: nominal {landed['nominal']:.4g}, DR {landed['dr']:.4g} (a vehicle still flying counts with its distance at T)",
            "holds": bool(landed["nominal"] == 1.0 and landed["dr"] == 1.0),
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
    return claims


def _notes(ctx, m: dict) -> str:
    runs, curves, val, seed_ratios, train_over, vk, seeds, fleet, pooled_ratio, seed0, old_ratio = m["runs"], m["curves"], m["val"], m["seed_ratios"], m["train_over"], m["vk"], m["seeds"], m["fleet"], m["pooled_ratio"], m["seed0"], m["old_ratio"]
    rows, oldrows, tail = tables(m)
    budget = {k: plateau(curves[k]) for k in runs}
    btxt = "; ".join(f"{k}: {b['iterations']} iterations, last-20 mean loss {b['last']:.4g}, change vs the 20 before {b['change']:+.1%}"
                     for k, b in budget.items())

    def vtxt(rows):
        return ", ".join(f"{r['iteration']}: {r['val_loss']:.3g} / {r['fleet_max']:.3g} m" for r in rows)

    valtxt = "; ".join(f"**{k}** {vtxt(v)}" for k, v in val.items())
    sr = np.array(list(seed_ratios.values()))
    ls = ctx.load(SPECS["dr"], train_over).spec
    notes = (
        "Scenario: terminal descent of a reusable lunar lander (2000 kg at touchdown, of which 1000 kg sloshing "
        "propellant nominally) from 30–50 m CoM altitude, ±20 m off target, ±2 m/s lateral and 1–3 m/s descent speed, "
        "±0.05 rad tilt. **The plant has a ground**: touchdown is the first instant the lower footpad (2 m below the CoM "
        "along the body axis, 1.5 m to either side) reaches z = 0, interpolated within the 0.1 s step; the engine is "
        "cut and the vehicle rests there. The MPC (rigid body, fuel lumped, total 2000 kg) aims its CoM at z = 0, 2 m "
        "below its standing height, so no descent stalls above the pad. **Mass model**: the main specs hold the total "
        "mass at 2000 kg (a gauged propellant load; the slosh draw only moves mass between the rigid body and the "
        "pendulum, `fixed_total_mass: true`); the variant (`fixed_total_mass=false`, the previous model) keeps the dry "
        "mass at 1000 kg so the slosh-mass draw is also a ±25 % total-mass error the MPC does not know about. "
        "Fleet: slosh mass U[500, 1500] kg, pendulum length U[0.15, 1.2] m, damping ratio U[0, 0.25] (DR training: "
        "U[700, 1300], U[0.25, 1.0], U[0.01, 0.15]). Loss (the same for both controllers, `kind: touchdown`): "
        f"(y_td)²/(1 m)² + ż_td²/(1 m/s)² + 4 ẏ_td² + 100 φ_td² + 25 φ̇_td², a running tilt and effort cost while airborne, "
        "and the footpad altitude² at T for a vehicle still flying. No tilt limit in the MPC (the measured peak tilt "
        "is in the table). Training budget (the same for both): "
        f"{ls.train.iterations} iterations × {ls.train.plants} plants × {ls.train.rollouts} rollout, Adam lr {ls.train.lr} "
        f"({ls.train.lr_schedule} schedule); "
        f"batch-loss windows (noisy: 16 fresh plants per iteration): {btxt}. **Convergence on fixed data** "
        f"(figure lander_validation.png; iteration: loss on a fixed held-out batch of {vk.get('plants', VAL_PLANTS)} plants of the "
        f"controller's own training distribution / worst landing error on a fixed fleet of {vk.get('fleet', VAL_FLEET)} vehicles "
        f"of the evaluation dispersion, seed {VAL_FLEET_SEED}): {valtxt}.\n\n"
        f"Worst-case ratio per fleet seed ({len(seeds)} fleets of {fleet}): min {sr.min():.3g}, median {np.median(sr):.3g}, "
        f"max {sr.max():.3g}; pooled {pooled_ratio:.3g}.\n\n"
        f"Touchdown metrics on the same seeded fleet ({fleet} vehicles, seed {seed0}):\n\n" + "\n".join(rows)
        + "\n\nWhere the tails come from (each controller's worst 1 % of the vehicles, mean error and median parameters; the counterfactual "
        "flies the same vehicles with the slosh parameters at nominal):\n\n" + "\n".join(tail)
        + "\n\n**The metric this report used before** (`landing_error` was then the horizontal miss at the fixed final "
        "time T = 20 s on a plant without ground, kept as `miss_at_T`): it scores a vehicle at T whatever its altitude — "
        "through the pad or still hovering — so it is not a landing error. The same trained controllers on the "
        f"free-flight plant (ground off), same fleet: max_DR / max_nominal = {old_ratio:.3g}.\n\n" + "\n".join(oldrows)
        + ("\n\nQuick budget: 2 training iterations, fleet 200; the ratio is not the paper-scale one." if ctx.quick else "")
    )
    return notes
