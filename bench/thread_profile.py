"""Where the time of a 2-thread compiled solve goes: inside the kernels vs the serial Python/torch
work around them, forward and backward, 1 vs 2 threads (run by hand, under bench-lock).

    PYTHONPATH=. python bench/thread_profile.py [--batch 1024] [--reps 9] [--rounds 4]
        [--families ...] [--env default OMP_WAIT_POLICY=PASSIVE ...]

Every `--env` setting runs in a fresh interpreter with that variable set before torch is
imported ("default": none). Each compiled batch goes through `qp/_threads.run`; this script wraps
is timed with cProfile (a few hundred Python calls per solve: its overhead is small), so
"kernel" is the wall time inside the numba calls and "outside" the rest of the call (validation,
numpy wrapping, torch ops, autograd). "others' CPU" is the CPU time the rest of the machine used
during a block, in cores (from /proc/stat less this process), "steal" the time the host took. Blocks of `--reps` calls per thread
count alternate `--rounds` times; medians per round, then the median and range over rounds.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _cpu():
    """(jiffies busy on the machine, jiffies of this process, jiffies stolen by the host)."""
    f = [int(x) for x in open("/proc/stat").readline().split()[1:]]
    me = open("/proc/self/stat").read().rsplit(")", 1)[1].split()
    return f[0] + f[1] + f[2] + f[5] + f[6], int(me[11]) + int(me[12]), f[7]


def child(args):
    import cProfile
    import pstats

    import torch

    sys.path.insert(0, str(ROOT / "bench"))
    import qp_families as fam

    from e2eqp_cli.qp import SolverOptions, solve_qp

    torch.set_num_threads(1)

    def kernel_s(prof):
        st = pstats.Stats(prof).stats
        return sum(v[3] for k, v in st.items() if k[0].endswith("_threads.py") and k[2] == "run")

    out = {}
    for name in args.families:
        data = fam.make(name, args.batch)
        H, q, G, h, E, b = data
        w = torch.randn(q.shape, dtype=q.dtype, generator=torch.Generator().manual_seed(1))

        def block(threads):
            rows = []
            c0 = _cpu()
            for _ in range(args.reps + 1):
                qq, hh = q.clone().requires_grad_(), h.clone().requires_grad_()
                pf, pb = cProfile.Profile(), cProfile.Profile()
                if args.torch_threads:
                    torch.set_num_threads(threads)
                t0 = time.perf_counter()
                pf.enable()
                z = solve_qp(H, qq, G, hh, E, b, options=SolverOptions(threads=threads))
                pf.disable()
                t1 = time.perf_counter()
                pb.enable()
                (z * w).sum().backward()
                pb.disable()
                t2 = time.perf_counter()
                torch.set_num_threads(1)
                rows.append((t1 - t0, kernel_s(pf), t2 - t1, kernel_s(pb)))
            c1 = _cpu()
            others = (c1[0] - c0[0]) - (c1[1] - c0[1])  # busy jiffies not of this process
            wall = sum(sum(r[0::2]) for r in rows)
            meds = [statistics.median(c) * 1e3 for c in zip(*rows[1:])]
            return meds + [others / 100 / wall, (c1[2] - c0[2]) / 100 / wall]

        block(2)
        out[name] = [(block(1), block(2)) for _ in range(args.rounds)]
        assert torch.get_num_threads() == 1
    print(json.dumps(out))


def summarize(tag, res):
    print(f"\n### {tag}\n")
    print("| family | fwd 1t | fwd 2t | fwd kernel 1t/2t | bwd 1t | bwd 2t | bwd kernel 1t/2t |"
          " outside 1t/2t | total speed-up median [min, max] | others' CPU, steal (cores) 1t/2t |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, rounds in res.items():
        med = lambda k, i: statistics.median(r[k][i] for r in rounds)  # noqa: E731
        sp = [(sum(r[0][i] for i in (0, 2))) / (sum(r[1][i] for i in (0, 2))) for r in rounds]
        out1 = med(0, 0) - med(0, 1) + med(0, 2) - med(0, 3)
        out2 = med(1, 0) - med(1, 1) + med(1, 2) - med(1, 3)
        print(f"| {name} | {med(0, 0):.2f} | {med(1, 0):.2f} | {med(0, 1):.2f} / {med(1, 1):.2f} |"
              f" {med(0, 2):.2f} | {med(1, 2):.2f} | {med(0, 3):.2f} / {med(1, 3):.2f} |"
              f" {out1:.2f} / {out2:.2f} | {statistics.median(sp):.2f} [{min(sp):.2f}, {max(sp):.2f}] |"
              f" {med(0, 4):.2f}, {med(0, 5):.2f} / {med(1, 4):.2f}, {med(1, 5):.2f} |")


def main():
    import qp_families as fam

    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--reps", type=int, default=9)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--families", nargs="+", default=[f for f in fam.FAMILIES if f != "projection"])
    ap.add_argument("--env", nargs="+", default=["default"])
    ap.add_argument("--torch-threads", action="store_true",
                    help="torch.set_num_threads(threads) around each call (the torch ops on 2 threads too)")
    ap.add_argument("--child", action="store_true")
    args = ap.parse_args()
    if args.child:
        return child(args)
    print(f"B = {args.batch}, float64, fwd+bwd, medians of {args.reps} calls per block, {args.rounds} rounds (ms)")
    for e in args.env:
        env = dict(os.environ)
        if e != "default":
            for kv in e.split(","):
                k, v = kv.split("=")
                env[k] = v
        cmd = [sys.executable, __file__, "--child", "--batch", str(args.batch), "--reps", str(args.reps),
               "--rounds", str(args.rounds), "--families", *args.families]
        cmd += ["--torch-threads"] if args.torch_threads else []
        p = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if p.returncode:
            print(p.stderr[-3000:])
            continue
        summarize(e, json.loads(p.stdout.strip().splitlines()[-1]))


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT / "bench"))
    main()
