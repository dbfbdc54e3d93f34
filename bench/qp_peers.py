"""e2eqp against its peers, side by side in one process, interleaved (bench/qp.py --peers).

    PYTHONPATH=. python bench/qp.py --peers [--batches 128 1024] [--families projection ...]
        [--solvers e2eqp moreau ...] [--reps 5] [--guard 10] [--out bench/qp_peers.md]
        [--training-step] [--seed 0] [--n 40 --m 80 --p 8] [--horizon N] [--proj-n 64]

The peers and what each row means: bench/qp_peer_fns.py (e2eqp, e2eqp-2t, moreau, qpax,
qpax-f32, proxsuite, proxsuite-omp2, qpth, cvxpylayers, cvxpylayers-moreau). Every repetition
runs every solver once forward and once forward+backward (L = Σ wᵢᵀzᵢ, gradients with respect
to q, h and b, the per-member data), in turn, so machine drift hits all of them alike; the
tables give medians. z error: max over the first K members of ‖z − z_ref‖∞ / (1 + ‖z_ref‖∞);
gradient error: the same for (∂L/∂q, ∂L/∂h, ∂L/∂b) against the exact implicit gradient on the
reference active set (`qp_families.reference`), both from the first timed repetition.

Bounded time: a peer is skipped at a batch size ("skipped: > G s per call") when one
forward+backward call there is predicted (from its per-member time at a smaller batch of the same
family, or from a probe at 8 members when there is none) or measured (its warm-up call) to take
more than --guard seconds (e2eqp's rows are never skipped); a peer whose warm-up call takes more than --slow seconds joins only
the first --slow-reps repetitions; qpth and the cvxpylayers rows run only at B ≤ --slow-max-batch.
The thread count (1 by default) is set for torch, OMP/MKL/RAYON and XLA before any peer is
imported; the -2t/-omp2 rows ask for 2 threads themselves, and the cpu/wall column says how many
they really kept busy (process CPU time over wall time of their timed calls).
"""

from __future__ import annotations

import os
import statistics
import sys
import threading
import time

SLOW_PEERS = ("qpth", "cvxpylayers", "cvxpylayers-moreau")
PROBE = 8
RUN = {"threads": 1, "verbose": False, "label": "", "hang": 0.0}  # thread count; progress lines


def _hung():
    """A call that never returned (qpax's XLA program waits forever at random on this machine, in a
    process of its own too: bench/RESULTS.md "Round 11"): say which, and end the run, whose --out
    already holds every finished part."""
    print(f"bench: {RUN['label']} did not return within {RUN['hang']:g} s (hung); the finished parts "
          "are in --out; exiting", file=sys.stderr, flush=True)
    os._exit(3)
PROBE_PEERS = SLOW_PEERS + ("qpax", "qpax-f32")


def set_threads(n: int):
    RUN["threads"] = n  # `_call` restores torch's count to it after each call
    os.environ["OMP_NUM_THREADS"] = os.environ["MKL_NUM_THREADS"] = str(n)
    os.environ["RAYON_NUM_THREADS"] = str(n)
    # idle OpenMP workers sleep instead of spinning: with spinning workers, qpax's XLA program
    # was seen to stall for minutes after e2eqp/proxsuite calls in the same process (random QP)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    os.environ["NUMBA_NUM_THREADS"] = os.environ.get("NUMBA_NUM_THREADS", str(max(n, 2)))
    os.environ["XLA_FLAGS"] = (f"--xla_cpu_multi_thread_eigen={'true' if n > 1 else 'false'} "
                               f"intra_op_parallelism_threads={n}")


def _rel(a, b):
    a, b = a.double(), b.double()
    return float(((a - b).abs().amax(-1) / (1 + b.abs().amax(-1))).max())


def _call(f, q, h, b, w, backward):
    """One timed call: (wall s, cpu s, z, leaves). The time includes freeing the call's graph
    (a peer's saved state: proxsuite keeps one QP object per member), as a training loop pays it. The
    size sweeps used to free it when the next solver's answer was assigned, inside that solver's timer:
    proxsuite's teardown, 6–10 ms at B = 1024, was e2eqp's in `dual_sizes` (round 8)."""
    import torch

    if backward:
        q, h = q.clone().requires_grad_(), h.clone().requires_grad_()
        b = None if b is None else b.clone().requires_grad_()
    dog = threading.Timer(RUN["hang"], _hung) if RUN["hang"] > 0 else None
    if dog is not None:
        dog.daemon = True
        dog.start()
    c, t = time.process_time(), time.perf_counter()
    if backward:
        z = f(q, h, b)
        (z * w).sum().backward()
    else:
        with torch.no_grad():
            z = f(q, h, b)
    zd = z.detach()
    del z  # frees the graph here, in this call's time
    el, cpu = time.perf_counter() - t, time.process_time() - c
    if dog is not None:
        dog.cancel()
    torch.set_num_threads(RUN["threads"])  # a peer may leave the process's thread count changed
    if RUN["verbose"]:
        print(f"    {RUN['label']}: {'fwd+bwd' if backward else 'fwd'} {el:.3f} s", file=sys.stderr, flush=True)
    return el, cpu, zd, (q, h, b)


def _probe(ctor, data, dtype, w, guard_s):
    """Per-member time of one forward+backward call at PROBE members (the second call; the first
    alone when it already exceeds the guard)."""
    H, q, G, h, E, b = data
    sl = (H, q[:PROBE], G, h[:PROBE], E, None if b is None else b[:PROBE])
    f, _ = ctor(sl, PROBE, dtype)
    args = (q[:PROBE].to(dtype), h[:PROBE].to(dtype), None if b is None else b[:PROBE].to(dtype), w[:PROBE])
    t = _call(f, *args, backward=True)[0]
    return (t if t > guard_s else _call(f, *args, backward=True)[0]) / PROBE


class Guard:
    """Per-member cost of each (family, peer) seen so far; predicts a call at a new batch size.
    Without a smaller batch of the same family, the peers that can take minutes per call (qpax,
    qpth, cvxpylayers) are probed at PROBE members first; the others (and those probed) are
    also stopped by their warm-up call."""

    def __init__(self, args):
        self.args, self.per_member = args, {}

    def predict(self, name, lbl, M, ctor, data, dtype, w):
        known = self.per_member.get((name, lbl))
        if known is None and M > PROBE and (lbl in PROBE_PEERS or M > 128):
            try:
                known = (_probe(ctor, data, dtype, w, self.args.guard), PROBE)
            except Exception:  # the full build reports the failure
                return None
        return None if known is None else (known[0] * M, known[1])

    def skip_reason(self, name, lbl, M, ctor, data, dtype, w):
        a = self.args
        if lbl.startswith("e2eqp"):  # the reference rows always run (their first call compiles)
            return None
        if lbl in SLOW_PEERS and M > a.slow_max_batch:
            return f"skipped: runs at B ≤ {a.slow_max_batch} only (--slow-max-batch)"
        pred = self.predict(name, lbl, M, ctor, data, dtype, w)
        if pred is not None and pred[0] > a.guard:
            return f"skipped: > {a.guard:g} s per call (predicted {pred[0]:.0f} s from B = {pred[1]})"
        return None


def _build(name, M, data, dtype, w, args, guard):
    from qp_peer_fns import PEERS

    peers, notes = {}, {}
    H, q, G, h, E, b = data
    qd, hd, bd, wd = q.to(dtype), h.to(dtype), None if b is None else b.to(dtype), w.to(dtype)
    for lbl in args.solvers:
        RUN["label"] = f"{name} B={M} {lbl}"
        why = guard.skip_reason(name, lbl, M, PEERS[lbl], data, dtype, wd)
        if why is None:
            try:
                f, note = PEERS[lbl](data, M, dtype)
                t0 = _call(f, qd, hd, bd, wd, backward=True)[0]  # warm-up: caches, first-call costs
                guard.per_member[(name, lbl)] = (t0 / M, M)
                if t0 > args.guard and not lbl.startswith("e2eqp"):
                    why = f"skipped: > {args.guard:g} s per call (first call took {t0:.1f} s)"
                else:
                    slow = t0 > args.slow and not lbl.startswith("e2eqp")
                    reps = min(args.reps, args.slow_reps) if slow else args.reps
                    peers[lbl] = (f, reps)
                    notes[lbl] = note or ""
            except Exception as e:
                why = f"failed: {type(e).__name__}: {str(e)[:160]}"
        if why is not None:
            notes[lbl] = why
            print(f"  {lbl}: {why}", flush=True)
    return peers, notes, (qd, hd, bd, wd)


def run_family(name, M, args, guard, dtype):
    """One family at one batch size: the interleaved timing; returns the rows (dicts)."""
    import qp_families as fam
    import torch

    data = fam.make(name, M, seed=args.seed, **args.sizes)
    H, q, G, h, E, b = data
    w = torch.randn(M, q.shape[1], dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    K = min(args.check, M)
    sm = []
    zr, gqr, ghr, gbr, frac = fam.reference(data, K, w, smooth_out=sm)
    sm = torch.tensor(sm)  # gradient errors over the members where a gradient exists
    peers, notes, (qd, hd, bd, wd) = _build(name, M, data, dtype, w, args, guard)
    times = {lbl: ([], [], []) for lbl in peers}
    errs = {}
    for rep in range(args.reps):
        for lbl, (f, reps) in peers.items():
            if rep >= reps:
                continue
            RUN["label"] = f"{name} B={M} {lbl} rep {rep}"
            tf, _, z, _ = _call(f, qd, hd, bd, wd, backward=False)
            tb, cb, _, (qq, hh, bb) = _call(f, qd, hd, bd, wd, backward=True)
            for lst, v in zip(times[lbl], (tf, tb, cb)):
                lst.append(v)
            if rep == 0:
                g = [qq.grad[:K], hh.grad[:K]] + ([bb.grad[:K]] if bb is not None else [])
                gr = [gqr, ghr] + ([gbr] if bb is not None else [])
                gerr = max(_rel(a[sm], c[sm]) for a, c in zip(g, gr)) if bool(sm.any()) else None
                errs[lbl] = (_rel(z[:K], zr), gerr)
    for lbl, (_, tbs, _) in times.items():  # the guard's per-member cost: the median call
        guard.per_member[(name, lbl)] = (statistics.median(tbs) / M, M)
    dims = {"n": q.shape[1], "m": G.shape[0], "p": 0 if E is None else E.shape[0], "frac_active": frac,
            "degenerate": int((~sm).sum()), "checked": K}
    rows = []
    for lbl in args.solvers:
        row = {"family": name, "B": M, "solver": lbl, "note": notes.get(lbl, "")} | dims
        if lbl in times:
            tfs, tbs, cbs = times[lbl]
            row |= {"fwd_ms": 1e3 * statistics.median(tfs), "fwdbwd_ms": 1e3 * statistics.median(tbs),
                    "cpu_per_wall": sum(cbs) / sum(tbs), "reps": len(tbs),
                    "z_err": errs[lbl][0], "grad_err": errs[lbl][1]}
        rows.append(row)
    return rows


def run(args):
    set_threads(args.threads)
    import qp_families as fam
    import qp_report
    import torch

    torch.set_num_threads(args.threads)
    RUN.update(threads=args.threads, verbose=args.verbose, hang=args.hang)
    dtype = getattr(torch, args.dtype)
    args.sizes = {"n": args.n, "m": args.m, "p": args.p, "proj_n": args.proj_n} | (
        {"di_N": args.horizon, "sparse_N": args.horizon, "chain_N": args.horizon} if args.horizon else {})
    sizes = fam.DEFAULT_SIZES | {k: v for k, v in args.sizes.items() if v is not None}
    print(f"torch {torch.__version__}, {args.dtype}, {args.threads} thread(s), medians of {args.reps} "
          f"interleaved repetitions; errors over the first {args.check} members; seed {args.seed}; "
          f"sizes {sizes}; guard {args.guard:g} s per call", flush=True)
    guard, rows, parts = Guard(args), [], []
    t_all = time.perf_counter()
    for M in sorted(args.batches):
        for name in args.families:
            t0 = time.perf_counter()
            r = run_family(name, M, args, guard, dtype)
            parts.append((f"{name} B={M}", time.perf_counter() - t0))
            rows += r
            print(qp_report.family_table(r), flush=True)
            print(f"(part took {parts[-1][1]:.0f} s)", flush=True)
            if args.out:  # after every part, so a run stopped by a timeout leaves what it measured
                qp_report.write(args.out, qp_report.summary(rows, args.solvers, None, qp_report.meta(args, sizes, parts)),
                                rows, None, qp_report.meta(args, sizes, parts))
    train = None
    if args.training_step:
        import train_step_peers

        t0 = time.perf_counter()
        train = train_step_peers.run(M=args.train_M, T=args.train_T, reps=args.train_reps, problems=["chain_hard"])
        parts.append(("training step (train_step_peers, chain_hard)", time.perf_counter() - t0))
    parts.append(("total", time.perf_counter() - t_all))
    meta = qp_report.meta(args, sizes, parts)
    text = qp_report.summary(rows, args.solvers, train, meta)
    print("\n" + text, flush=True)
    if args.out:
        qp_report.write(args.out, text, rows, train, meta)
        print(f"wrote {args.out} and {qp_report.json_path(args.out)}", file=sys.stderr)
    return rows
