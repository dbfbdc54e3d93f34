"""Wall time and the driver's peak RSS of `e2eqp eval --fleet N` with the fleet in seeded shards,
in one process and over Ray (`--address local`), and the same numbers from both.

    PYTHONPATH=. python bench/fleet_shards.py [--spec specs/di_entropic.yaml] [--fleet 100000 1000000]
        [--modes local ray] [--set initial_state.common=false] [--baseline-tree DIR]

Each evaluation is a fresh `e2eqp eval SPEC --untrained` process, timed end to end (interpreter,
imports, the rollouts, eval.json and the per-vehicle CSV). Peak RSS is the driver process's own
VmHWM (read from /proc while it runs; Ray's worker processes are not counted — they hold one shard
each). `--baseline-tree` runs the same command with another checkout's code (e.g. the code before
sharding, one batch of the whole fleet) for comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(cmd: list[str], tree: Path) -> tuple[float, int, int]:
    """(wall s, peak RSS bytes of the process, exit code)."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, env=env, cwd=tree, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    peak = 0
    status = Path(f"/proc/{p.pid}/status")
    while p.poll() is None:
        try:
            for line in status.read_text().splitlines():
                if line.startswith("VmHWM:"):
                    peak = max(peak, int(line.split()[1]) * 1024)
        except OSError:
            pass
        time.sleep(0.1)
    wall = time.perf_counter() - t0
    if p.returncode:
        sys.stderr.write(p.stderr.read().decode()[-2000:])
    return wall, peak, p.returncode


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", default="specs/di_entropic.yaml")
    ap.add_argument("--fleet", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--modes", nargs="+", default=["local", "ray"])
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--baseline-tree", type=Path, default=None)
    a = ap.parse_args(argv)
    exe = [sys.executable, "-m", "e2eqp_cli.cli", "eval", a.spec, "--untrained"]
    for s in a.sets:
        exe += ["--set", s]
    rows = []
    for n in a.fleet:
        results = {}
        variants = [(m, ROOT) for m in a.modes] + ([("baseline", a.baseline_tree)] if a.baseline_tree else [])
        for mode, tree in variants:
            out = Path(tempfile.mkdtemp(prefix=f"fleet-{mode}-"))
            cmd = exe + ["--fleet", str(n), "--out", str(out)] + (["--address", "local", "--workers", str(a.workers)] if mode == "ray" else [])
            wall, peak, rc = run(cmd, tree)
            ev = next(out.rglob("eval-*.json"), None)
            d = json.loads(ev.read_text()) if ev is not None else {}
            results[mode] = d
            rows.append({"fleet": n, "mode": mode, "wall_s": wall, "peak_rss_mib": peak / 2**20, "rc": rc,
                         "rollout_s": d.get("shards", {}).get("rollout_s"), "shards": d.get("shards", {}).get("count")})
            print(json.dumps(rows[-1]), flush=True)
        ms = [results[m].get("metrics") for m in a.modes if results.get(m)]
        same = all(m == ms[0] for m in ms[1:]) if len(ms) > 1 else None
        print(json.dumps({"fleet": n, "identical_metrics_across_modes": same}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
