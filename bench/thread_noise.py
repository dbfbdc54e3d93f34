"""Is a slow 2-thread solve the solver's fault or the machine's? (run by hand, under bench-lock)

    PYTHONPATH=. python bench/thread_noise.py [--seconds 60] [--batch 1024] [--families random di_mpc]

Over `--seconds` shared by the families, one family after the other, round after round (forward solves, torch at 1 thread):
- `1t`: this process solves the batch of B at threads=1;
- `2t`: this process solves it at threads=2 (one OpenMP region, the batch in claimed pieces);
- `2p`: this process and a second one (a separate interpreter, no memory shared, no OpenMP)
  each solve half the batch at threads=1 at the same moment; the time is the slower of the two.

1t/2t is the 2-thread speed-up, 1t/2p what two independent processes give on the same two
cores at the same moment. If 2t tracks 2p round by round, a slow 2-thread round is the machine
(two busy vCPUs slowing each other, a host-side effect no guest code can remove), not the
solver's threading; if 2p stays near 2 while 2t drops, the fault is inside the process.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _setup(families, batch):
    import torch

    sys.path.insert(0, str(ROOT / "bench"))
    sys.path.insert(0, str(ROOT))
    import qp_families as fam

    from e2eqp_cli.qp import SolverOptions, solve_qp

    torch.set_num_threads(1)
    data = {f: fam.make(f, batch) for f in families}
    half = {f: tuple(x if x is None or x.dim() < 2 or x.shape[0] != batch else x[: batch // 2]
                     for x in d) for f, d in data.items()}

    def solve(f, threads, full=True):
        t0 = time.perf_counter()
        solve_qp(*(data if full else half)[f], options=SolverOptions(threads=threads))
        return time.perf_counter() - t0

    return solve


def _helper(conn, families, batch):
    solve = _setup(families, batch)
    for f in families:
        solve(f, 1, False)
    conn.send("ready")
    while True:
        f = conn.recv()
        if f is None:
            return
        conn.send(solve(f, 1, False))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--families", nargs="+", default=["random", "di_mpc"])
    args = ap.parse_args()
    ctx = mp.get_context("spawn")
    a, b = ctx.Pipe()
    p = ctx.Process(target=_helper, args=(b, args.families, args.batch), daemon=True)
    p.start()
    solve = _setup(args.families, args.batch)
    for f in args.families:
        solve(f, 1), solve(f, 2), solve(f, 1, False)
    assert a.recv() == "ready"
    rows = {f: [] for f in args.families}
    for f in args.families:  # one family at a time: the solver's one-entry caches stay warm
        t_end = time.time() + args.seconds / len(args.families)
        while time.time() < t_end:
            t1, t2, h = solve(f, 1), solve(f, 2), solve(f, 1, False)
            a.send(f)
            mine = solve(f, 1, False)
            rows[f].append((t1, t2, max(mine, a.recv()), h))
    a.send(None)
    p.join(10)
    print(f"B = {args.batch}, forward, {args.seconds:.0f} s, per round: 1t/2t the 2-thread speed-up;"
          " 2p/h how much slower half the batch is with the other process solving the other half at"
          " the same moment than alone (1: no interference); 2t/2p the 2-thread solve against the"
          " two processes (1: threading adds nothing to what the machine does)")
    q = lambda x, k: statistics.quantiles(x, n=10)[k]  # noqa: E731
    for f, rs in rows.items():
        cols = {"1t/2t": [r[0] / r[1] for r in rs], "2p/h": [r[2] / r[3] for r in rs],
                "2t/2p": [r[1] / r[2] for r in rs]}
        print(f"\n{f}: {len(rs)} rounds, 1t median {statistics.median(r[0] for r in rs) * 1e3:.2f} ms,"
              f" half alone {statistics.median(r[3] for r in rs) * 1e3:.2f} ms")
        for k, x in cols.items():
            print(f"  {k:6s} median {statistics.median(x):.2f}  p10 {q(x, 0):.2f}  p90 {q(x, 8):.2f}"
                  f"  min {min(x):.2f}  max {max(x):.2f}")
        s2t, i2p = cols["1t/2t"], cols["2p/h"]
        print(f"  rounds with 1t/2t < 1.7: {sum(x < 1.7 for x in s2t)} of {len(rs)};"
              f" correlation of 1t/2t with 2p/h: {statistics.correlation(s2t, i2p):.2f}")
        step = max(1, len(rs) // 40)
        for k, x in cols.items():
            print(f"  timeline {k:6s}", " ".join(f"{v:.1f}" for v in x[::step]))


if __name__ == "__main__":
    main()
