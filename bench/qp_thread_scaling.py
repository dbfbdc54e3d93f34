"""1 vs 2 threads on the compiled paths (run by hand, under a quiet machine).

    PYTHONPATH=. python bench/qp_thread_scaling.py [--batch 1024] [--mode paired|blocked]
        [--seconds 4] [--no-reference] [--reps 9] [--rounds 3]
        [--families random chain_hard chain_soft di_mpc sparse_mpc projection] [--dtype float64]

For every family of bench/qp_families.py: the wall time of solve_qp forward+backward
(L = Σ wᵢᵀzᵢ, gradients with respect to q and h) with SolverOptions(threads=1) and threads=2,
torch at 1 thread.

--mode paired (the default): every round alternates a 1-thread call and a 2-thread call, call by
call, for `--seconds`; a pair's speed-up is its 1-thread time over its 2-thread time, and a round
gives the median over its pairs (with the quartiles). The two calls of a pair are a few ms
apart, so that both see the machine in the same state: this 2-vCPU box runs the same call 1.5×
slower or faster for seconds at a time (bench/RESULTS.md, Round 15), which a block of calls at
one thread count and then a block at the other turned into 1.0–2.0× swings of the speed-up.

With --mode paired, each pair is followed by one pair of each of two kernels with no e2eqp code
(bench/box_reference.py: a register-only chain, and a stand-in for a bound member's step over a
batch of 1024), sized to the family's 1-thread time: their speed-ups ("box: compute", "box:
member") say what the machine gave two threads in the same seconds (--no-reference: leave them out).

--mode blocked: each thread count runs `--reps` calls in a row (a block, ≥ `--min-block` s),
the blocks alternate `--rounds` times; the speed-up is 1-thread median / 2-thread median per
round (the method of Rounds 8–14).

A 2-thread number is only meaningful with both cores free: bench-lock keeps the other
benchmarks and heavy jobs off, not every short command, so each round also gives the CPU time
the rest of the machine used meanwhile ("others", in cores, from /proc/stat less this process).
A round where it exceeds `--quiet` (0.1 core) is marked "busy"; the summary gives the median
over all rounds and over the quiet ones (bench/thread_profile.py splits the time further;
bench/thread_noise.py compares 2 threads with two processes, to tell the solver's share of a
slow round from the machine's).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import qp_families as fam  # noqa: E402

from e2eqp_cli.qp import SolverOptions, solve_qp  # noqa: E402


def _cpu():
    """(jiffies busy on the machine, jiffies of this process)."""
    f = [int(x) for x in open("/proc/stat").readline().split()[1:]]
    me = open("/proc/self/stat").read().rsplit(")", 1)[1].split()
    return f[0] + f[1] + f[2] + f[5] + f[6], int(me[11]) + int(me[12])


def _block(data, w, threads, reps):
    """(median ms of `reps` calls, the cores the rest of the machine used meanwhile)."""
    H, q, G, h, E, b = data
    ts = []
    c0, t0 = _cpu(), time.perf_counter()
    for _ in range(reps + 1):
        qq, hh = q.clone().requires_grad_(), h.clone().requires_grad_()
        t = time.perf_counter()
        z = solve_qp(H, qq, G, hh, E, b, options=SolverOptions(threads=threads))
        (z * w).sum().backward()
        ts.append(time.perf_counter() - t)
    (b1, m1), wall = _cpu(), time.perf_counter() - t0
    return statistics.median(ts[1:]) * 1e3, ((b1 - c0[0]) - (m1 - c0[1])) / 100 / wall


def _call(data, w, opts):
    """The wall time of one forward+backward."""
    H, q, G, h, E, b = data
    qq, hh = q.clone().requires_grad_(), h.clone().requires_grad_()
    t = time.perf_counter()
    z = solve_qp(H, qq, G, hh, E, b, options=opts)
    (z * w).sum().backward()
    return time.perf_counter() - t


def _paired(data, w, seconds, ref=None):
    """(median 1-thread ms, median 2-thread ms, the pair speed-ups, others' cores, the box
    reference's pair speed-ups by kind) of a round of 1-thread and 2-thread calls alternated for
    `seconds`; after each pair, one pair of each `ref` kernel (bench/box_reference.py)."""
    o1, o2 = SolverOptions(threads=1), SolverOptions(threads=2)
    t1, t2, r = [], [], []
    box = {k: [] for k in (ref.KINDS if ref else ())}
    c0, t0 = _cpu(), time.perf_counter()
    while time.perf_counter() - t0 < seconds or len(r) < 5:
        a, b = _call(data, w, o1), _call(data, w, o2)
        t1.append(a)
        t2.append(b)
        r.append(a / b)
        for i, k in enumerate(box):
            box[k].append(ref.pair(i))
    (b1, m1), wall = _cpu(), time.perf_counter() - t0
    return (statistics.median(t1) * 1e3, statistics.median(t2) * 1e3, r,
            ((b1 - c0[0]) - (m1 - c0[1])) / 100 / wall, box)


def _quartiles(x):
    q = statistics.quantiles(x, n=4)
    return q[0], q[2]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--reps", type=int, default=9, help="calls per block at least (--mode blocked)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--min-block", type=float, default=0.5,
                    help="(--mode blocked) seconds a block lasts at least (more calls than --reps for a fast family), so"
                         " that /proc/stat's 10 ms ticks resolve the others' CPU time")
    ap.add_argument("--quiet", type=float, default=0.1,
                    help="a round is busy when the rest of the machine used more cores than this")
    ap.add_argument("--families", nargs="+", default=list(fam.FAMILIES))
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--mode", default="paired", choices=["paired", "blocked"])
    ap.add_argument("--seconds", type=float, default=4.0, help="the length of a paired round")
    ap.add_argument("--no-reference", action="store_true",
                    help="(--mode paired) leave out the box reference (bench/box_reference.py) measured after each pair")
    args = ap.parse_args()
    torch.set_num_threads(1)
    dt = getattr(torch, args.dtype)
    how = (f"pairs of a 1-thread and a 2-thread call alternated for {args.seconds} s a round, the"
           " median pair speed-up [quartiles]" if args.mode == "paired" else
           f"medians of ≥ {args.reps} calls per block (≥ {args.min_block} s)")
    print(f"B = {args.batch}, {args.dtype}, torch 1 thread, {how}")
    use_ref = args.mode == "paired" and not args.no_reference
    if use_ref:
        from box_reference import Reference  # numba compiles it: only when asked for
    print("| family | path | round | 1 thread ms | 2 threads ms | speed-up | others (cores) |"
          + (" box: compute | box: member |" if use_ref else ""))
    print("|---|---|---|---|---|---|---|" + ("---|---|" if use_ref else ""))
    summary = []
    for name in args.families:
        data = tuple(None if x is None else x.to(dt) for x in fam.make(name, args.batch))
        w = torch.randn(data[1].shape, dtype=dt, generator=torch.Generator().manual_seed(1))
        _, info = solve_qp(*data, options=SolverOptions(threads=2), return_info=True)
        t = time.perf_counter()
        _block(data, w, 1, 1)
        reps = max(args.reps, int(args.min_block / (time.perf_counter() - t) * 2))  # ≥ min_block s a block
        ref = Reference(statistics.median(_call(data, w, SolverOptions(threads=1)) for _ in range(3))) if use_ref else None
        sp, quiet, boxes = [], [], {k: [] for k in (ref.KINDS if ref else ())}
        for r in range(args.rounds):
            box = {}
            if args.mode == "paired":
                t1, t2, pairs, others, box = _paired(data, w, args.seconds, ref)
                x = statistics.median(pairs)
                lo, hi = _quartiles(pairs)
                cell = f"{x:.2f} [{lo:.2f}, {hi:.2f}], {len(pairs)} pairs"
                for k, v in box.items():
                    boxes[k].append(statistics.median(v))
            else:
                (t1, o1), (t2, o2) = _block(data, w, 1, reps), _block(data, w, 2, reps)
                x, others = t1 / t2, max(o1, o2)
                cell = f"{x:.2f}"
            busy = others > args.quiet
            sp.append(x)
            if not busy:
                quiet.append(x)
            cells = "".join(f" {statistics.median(v):.2f} [{_quartiles(v)[0]:.2f}, {_quartiles(v)[1]:.2f}] |"
                            for v in box.values())
            print(f"| {name} | {info.path} | {r + 1} | {t1:.2f} | {t2:.2f} | {cell} |"
                  f" {others:.2f}{' busy' if busy else ''} |{cells}", flush=True)
        assert torch.get_num_threads() == 1
        med_q = f"{statistics.median(quiet):.2f} [{min(quiet):.2f}, {max(quiet):.2f}]" if quiet else "-"
        ref_cells = "".join(f" {statistics.median(v):.2f} [{min(v):.2f}, {max(v):.2f}] |" for v in boxes.values())
        summary.append(f"| {name} | {statistics.median(sp):.2f} [{min(sp):.2f}, {max(sp):.2f}] |"
                       f" {len(quiet)} of {len(sp)} | {med_q} |{ref_cells}")
    print(f"\n| family | speed-up ({args.mode}), median [min, max] over the rounds | quiet rounds |"
          " over the quiet rounds |" + (" box: compute | box: member |" if use_ref else ""))
    print("|---|---|---|---|" + ("---|---|" if use_ref else ""))
    print("\n".join(summary))

if __name__ == "__main__":
    main()
