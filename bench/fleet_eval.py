"""Time `e2eqp eval RUN --fleet 1000` for the lander's nominal and DR controllers and draw the
landing-radius figure (fraction of the fleet within r, upper-tail inset) into bench/.

    PYTHONPATH=. python bench/fleet_eval.py --out runs [--fleet 1000] [--threads default,1] [--write-results]

Needs a trained run of each spec under --out (`e2eqp train specs/lander_nominal.yaml` and
`specs/lander_dr.yaml`; the latest run with a checkpoint is taken). Each `e2eqp eval` is a fresh
process, timed end to end (interpreter start, imports, spec, the rollout of the whole fleet with
one QP batch per step, eval.json); eval.json's `wall_s` is the rollout alone. `--threads` repeats
the timing with OMP_NUM_THREADS set (`default`: inherited), since on a shared, oversubscribed
machine torch's intra-op threads can cost more than they give.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SPECS = {"nominal": "lander_nominal", "dr": "lander_dr"}


def latest_run(out: Path, name: str) -> Path:
    runs = sorted(p for p in (out / name).glob("*") if (p / "checkpoint.pt").exists())
    if not runs:
        raise SystemExit(f"no trained run of `{name}` under {out}: run `e2eqp train specs/{name}.yaml --out {out}` first")
    return runs[-1]


def time_cli_eval(run: Path, out: Path, fleet: int, threads: str) -> tuple[float, dict]:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    if threads != "default":
        env["OMP_NUM_THREADS"] = threads
    cmd = [sys.executable, "-m", "e2eqp_cli.cli", "eval", str(run), "--fleet", str(fleet), "--out", str(out)]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=env, cwd=ROOT, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    return wall, json.loads((run / "eval.json").read_text())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "runs")
    ap.add_argument("--fleet", type=int, default=1000)
    ap.add_argument("--threads", default="default,1", help="comma-separated OMP_NUM_THREADS settings to time")
    ap.add_argument("--figure", type=Path, default=ROOT / "bench" / "lander_landing_radius.png")
    ap.add_argument("--write-results", action="store_true", help="replace the `## Fleet evaluation` section of bench/RESULTS.md")
    a = ap.parse_args(argv)
    import torch

    sys.path.insert(0, str(ROOT))
    from e2eqp_cli.evaluate import run_evaluation
    from e2eqp_cli.experiments.lander import plot_landing, worst_ratio

    runs = {k: latest_run(a.out, n) for k, n in SPECS.items()}
    timing, summaries = [], {}
    for th in a.threads.split(","):
        for k, run in runs.items():
            wall, s = time_cli_eval(run, a.out, a.fleet, th.strip())
            summaries[k] = s
            timing.append((k, th.strip(), wall, s["wall_s"]))
            print(f"{k:8s} OMP_NUM_THREADS={th.strip():8s} e2eqp eval: {wall:6.1f} s end to end, rollout {s['wall_s']:6.1f} s", flush=True)
    # the per-vehicle errors for the figure (same seeded fleet as above)
    torch.set_num_threads(1)
    err = {k: run_evaluation(run, a.out, fleet=a.fleet).per_rollout["landing_error"] for k, run in runs.items()}
    plot_landing(err, a.figure, f"lunar lander with slosh, same fleet of {a.fleet}")
    ratio = worst_ratio(err["dr"], err["nominal"])
    lines = [
        "## Fleet evaluation", "",
        f"Lunar lander with fuel slosh (§IV-A): `e2eqp eval RUN --fleet {a.fleet}` for the nominal and the "
        "domain-randomized MPC (one batched QP of the whole fleet per step, 200 steps, N = 10: 20 inputs, "
        "40 inequalities per vehicle). Machine: this shared 2-core CPU box (load from other users varies; "
        "numbers are wall-clock). Rerun: `PYTHONPATH=. python bench/fleet_eval.py --out RUNS --write-results`.", "",
        "| controller | OMP_NUM_THREADS | `e2eqp eval` end to end (s) | rollout only (s) |", "|---|---|---|---|",
    ]
    lines += [f"| {k} | {th} | {w:.1f} | {r:.1f} |" for k, th, w, r in timing]
    lines += ["", "| controller | landing error median (m) | p95 | p99 | max | constraints held | QP status |", "|---|---|---|---|---|---|---|"]
    for k, s in summaries.items():
        le = s["metrics"]["landing_error"]
        lines.append(f"| {k} | {le['median']:.3g} | {le['p95']:.3g} | {le['p99']:.3g} | {le['max']:.3g} | "
                     f"{s['experiment'].get('constraints_held_fraction')} | {s['qp_status_counts']} |")
    lines += ["", f"Worst landing error, DR / nominal: **{ratio:.3g}** (paper: < 1/3). Figure: "
              f"`{a.figure.relative_to(ROOT) if a.figure.is_relative_to(ROOT) else a.figure}`.", ""]
    text = "\n".join(lines)
    print(text)
    if a.write_results:
        path = ROOT / "bench" / "RESULTS.md"
        old = path.read_text() if path.exists() else "# Benchmarks\n"
        # replace only this section: from its heading to the next `## ` heading (or the end)
        pat = re.compile(r"^## Fleet evaluation\n.*?(?=^## |\Z)", re.S | re.M)
        new = pat.sub(lambda _: text + "\n", old) if pat.search(old) else old.rstrip("\n") + "\n\n" + text + "\n"
        path.write_text(new)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
