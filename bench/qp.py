"""Benchmark of e2eqp's solve_qp against cvxpylayers, qpth and proxsuite (run by hand).

    PYTHONPATH=. python bench/qp.py [--batches 128 1024] [--reps 5] [--peers-1024]

Problems: (a) projection QP, 64 hidden units; (b) condensed double-integrator MPC, N = 20,
|u| ≤ 1; (c) 6-state 2-input MPC, N = 30, sparse (states as variables, dynamics as
equalities) and condensed; plus one training step (M = 128 rollouts × T = 100 steps of (b)).
Medians of forward and forward+backward, float64. Accuracy: max relative ‖z − z_ref‖ over
the first 8 members against the exact reference (tight Clarabel active set + KKT solve).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import warnings
from pathlib import Path

if __name__ == "__main__" and "--peers" in sys.argv:  # thread counts into the env before torch loads
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from qp_peers import set_threads

    set_threads(int(sys.argv[sys.argv.index("--threads") + 1]) if "--threads" in sys.argv else 1)

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "qp"))
from reference import batch_reference  # noqa: E402

from e2eqp_cli.qp import solve_qp  # noqa: E402

warnings.filterwarnings("ignore")
f64 = torch.float64


# ----------------------------------------------------------------------------- private MPC builders
def _mpc_matrices(A, B, N, Q, R):
    nx, nu = B.shape
    Phi = torch.cat([torch.linalg.matrix_power(A, k + 1) for k in range(N)], 0)
    Gam = torch.zeros(N * nx, N * nu, dtype=f64)
    for i in range(N):
        for j in range(i + 1):
            Gam[i * nx:(i + 1) * nx, j * nu:(j + 1) * nu] = torch.linalg.matrix_power(A, i - j) @ B
    Qb = torch.block_diag(*[Q] * N)
    Rb = torch.block_diag(*[R] * N)
    return Phi, Gam, Qb, Rb


def condensed_mpc(A, B, N, Q, R, x0, umax=1.0):
    """H = 2(ΓᵀQ̄Γ + R̄), q = 2ΓᵀQ̄Φx0, |u| ≤ umax."""
    Phi, Gam, Qb, Rb = _mpc_matrices(A, B, N, Q, R)
    H = 2 * (Gam.T @ Qb @ Gam + Rb)
    H = 0.5 * (H + H.T)
    q = 2 * x0 @ (Gam.T @ Qb @ Phi).T
    nU = Gam.shape[1]
    I = torch.eye(nU, dtype=f64)
    return H, q, torch.cat([I, -I]), torch.full((2 * nU,), umax, dtype=f64), None, None


def sparse_mpc(A, B, N, Q, R, x0, umax=1.0):
    """w = (x_1..x_N, u_0..u_{N-1}); x_{k+1} = A x_k + B u_k as equalities."""
    nx, nu = B.shape
    nX, nU = N * nx, N * nu
    H = 2 * torch.block_diag(torch.block_diag(*[Q] * N), torch.block_diag(*[R] * N))
    E = torch.zeros(nX, nX + nU, dtype=f64)
    for k in range(N):
        E[k * nx:(k + 1) * nx, k * nx:(k + 1) * nx] = torch.eye(nx, dtype=f64)
        E[k * nx:(k + 1) * nx, nX + k * nu:nX + (k + 1) * nu] = -B
        if k:
            E[k * nx:(k + 1) * nx, (k - 1) * nx:k * nx] = -A
    b = torch.zeros(x0.shape[0], nX, dtype=f64)
    b[:, :nx] = x0 @ A.T
    G = torch.zeros(2 * nU, nX + nU, dtype=f64)
    G[:nU, nX:] = torch.eye(nU, dtype=f64)
    G[nU:, nX:] = -torch.eye(nU, dtype=f64)
    q = torch.zeros(x0.shape[0], nX + nU, dtype=f64)
    return H, q, G, torch.full((2 * nU,), umax, dtype=f64), E, b


from qp_families import double_integrator, six_state  # noqa: E402 (the models, one home)


def problems(M, seed=0):
    g = torch.Generator().manual_seed(seed)
    out = {}
    I = torch.eye(64, dtype=f64)
    out["(a) projection n=64"] = (I, -torch.randn(M, 64, generator=g, dtype=f64), -I, torch.zeros(64, dtype=f64), None, None)
    A, B = double_integrator()
    x0 = torch.randn(M, 2, generator=g, dtype=f64) * torch.tensor([4.0, 2.0], dtype=f64)
    out["(b) DI MPC N=20"] = condensed_mpc(A, B, 20, torch.eye(2, dtype=f64), 0.1 * torch.eye(1, dtype=f64), x0)
    A6, B6 = six_state()
    x6 = torch.randn(M, 6, generator=g, dtype=f64) * 2.0
    Q6, R6 = torch.eye(6, dtype=f64), 0.1 * torch.eye(2, dtype=f64)
    out["(c) 6x2 MPC N=30 sparse"] = sparse_mpc(A6, B6, 30, Q6, R6, x6)
    out["(c) 6x2 MPC N=30 condensed"] = condensed_mpc(A6, B6, 30, Q6, R6, x6)
    return out


# ----------------------------------------------------------------------------- solvers under test
def ours(H, q, G, h, E, b):
    return solve_qp(H, q, G, h, E, b)


def proxsuite_fn():
    from proxsuite.torch.qplayer import QPFunction

    layer = QPFunction(eps=1e-9, maxIter=1000)

    def f(H, q, G, h, E, b):
        empty = torch.empty(0, dtype=f64)
        return layer(H, q, empty if E is None else E, empty if b is None else b, G,
                     torch.full_like(h, -1e20), h)[0]

    return f


def qpth_fn():
    from qpth.qp import QPFunction, QPSolvers

    layer = QPFunction(verbose=-1, eps=1e-12, maxIter=50, solver=QPSolvers.PDIPM_BATCHED)

    def f(H, q, G, h, E, b):
        empty = torch.empty(0, dtype=f64)
        return layer(H, q, G, h, empty if E is None else E, empty if b is None else b)

    return f


def cvxpylayers_fn(data, solver):
    import cvxpy as cp
    from cvxpylayers.torch import CvxpyLayer

    H, q, G, h, E, b = data
    n = q.shape[1]
    x = cp.Variable(n)
    L = torch.linalg.cholesky(H).numpy()  # H is constant here: a constant cost keeps DPP
    qp_ = cp.Parameter(n)
    hp = cp.Parameter(G.shape[0])
    cons = [G.numpy() @ x <= hp]
    params = [qp_, hp]
    if E is not None:
        bp = cp.Parameter(E.shape[0])
        cons.append(E.numpy() @ x == bp)
        params.append(bp)
    prob = cp.Problem(cp.Minimize(0.5 * cp.sum_squares(L.T @ x) + qp_ @ x), cons)
    layer = CvxpyLayer(prob, parameters=params, variables=[x], solver=solver)

    def f(H_, q_, G_, h_, E_, b_):
        args = [q_, h_.expand(q_.shape[0], -1)] + ([b_] if b_ is not None else [])
        return layer(*args)[0]

    return f, True  # only q, h, b are parameters for cvxpylayers


# ----------------------------------------------------------------------------- timing
def _time(fn, data, reps, backward):
    H, q, G, h, E, b = data
    w = torch.randn(q.shape, dtype=f64, generator=torch.Generator().manual_seed(1))
    ts = []
    for _ in range(reps):
        qq = q.clone().requires_grad_(backward)
        hh = h.clone().requires_grad_(backward)
        bb = None if b is None else b.clone().requires_grad_(backward)
        t = time.perf_counter()
        z = fn(H, qq, G, hh, E, bb)
        if backward:
            (z * w).sum().backward()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), z.detach()


def _acc(z, zref):
    k = zref.shape[0]
    return float(((z[:k] - zref).norm(dim=1) / (1 + zref.norm(dim=1))).max())


def _floor(data, reps=5):
    """Time of the batched Cholesky our path needs alone: S of size m+p per member, times the
    number of active-set iterations (the backward reuses the last one)."""
    H, q, G, h, E, b = data
    _, info = solve_qp(H, q, G, h, E, b, return_info=True)
    k = (0 if G is None else G.shape[-2]) + (0 if E is None else E.shape[-2])
    its = int(info.iterations.max())
    S = torch.eye(k, dtype=f64).expand(q.shape[0], k, k).clone() * 2
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        torch.linalg.cholesky_ex(S)
        ts.append(time.perf_counter() - t)
    return statistics.median(ts) * its, its


def _grad_fd_error(data):
    """Directional derivative of (z·w) along q and h vs central differences, 4 members."""
    H, q, G, h, E, b = data
    q, h = q[:4].clone(), h.clone()
    b = None if b is None else b[:4]
    w = torch.randn(q.shape, dtype=f64, generator=torch.Generator().manual_seed(2))
    dq = torch.randn(q.shape, dtype=f64, generator=torch.Generator().manual_seed(3))
    qq = q.clone().requires_grad_()
    (solve_qp(H, qq, G, h, E, b) * w).sum().backward()
    eps = 1e-6
    fd = ((solve_qp(H, q + eps * dq, G, h, E, b) * w).sum() - (solve_qp(H, q - eps * dq, G, h, E, b) * w).sum()) / (2 * eps)
    return abs(float((qq.grad * dq).sum() - fd)) / (1 + abs(float(fd)))


# ----------------------------------------------------------------------------- training step
def training_step(kind, M=128, T=100):
    """M rollouts × T steps of (b) with a learnable input weight, then backward."""
    A, B = double_integrator()
    g = torch.Generator().manual_seed(5)
    x = torch.randn(M, 2, generator=g, dtype=f64) * torch.tensor([4.0, 2.0], dtype=f64)
    logr = torch.tensor(np.log(0.1), dtype=f64, requires_grad=True)
    qw = torch.ones(2, dtype=f64, requires_grad=True)
    Phi, Gam, Qb, Rb = _mpc_matrices(A, B, 20, torch.eye(2, dtype=f64), torch.eye(1, dtype=f64))
    solve = proxsuite_fn() if kind == "proxsuite" else None
    t = time.perf_counter()
    Qd = torch.diag(qw.repeat(20))
    H = 2 * (Gam.T @ Qd @ Gam + torch.exp(logr) * torch.eye(20, dtype=f64))
    H = 0.5 * (H + H.T)
    F = 2 * (Gam.T @ Qd @ Phi).T
    I = torch.eye(20, dtype=f64)
    G, h = torch.cat([I, -I]), torch.ones(40, dtype=f64)
    loss = 0.0
    warm = None
    for _ in range(T):
        q = x @ F
        if kind == "ours":
            z, info = solve_qp(H, q, G, h, warm_start=warm, return_info=True)
            a = info.active
            # shift the active set one step along the horizon (upper and lower halves)
            warm = torch.cat([a[:, 1:20], a[:, 19:20], a[:, 21:40], a[:, 39:40]], 1)
        else:
            z = solve(H, q, G, h, None, None)
        u = z[:, :1]
        x = x @ A.T + u @ B.T
        loss = loss + (x * x).sum() + 0.1 * (u * u).sum()
    loss.backward()
    return time.perf_counter() - t


def warm_hit_floor(M=128, reps=200):
    """Per-call cost of one (b) call at batch M when the warm start is already the exact final
    active set (the best any warm-start strategy can do with this solver): forward, and forward +
    backward of the QP node alone (H and q as leaves). Times 100 steps: the QP's share of the
    training step at a perfect warm start."""
    A, B = double_integrator()
    g = torch.Generator().manual_seed(5)
    x = torch.randn(M, 2, generator=g, dtype=f64) * torch.tensor([4.0, 2.0], dtype=f64)
    Phi, Gam, _, _ = _mpc_matrices(A, B, 20, torch.eye(2, dtype=f64), torch.eye(1, dtype=f64))
    qw = torch.ones(2, dtype=f64, requires_grad=True)
    logr = torch.tensor(np.log(0.1), dtype=f64, requires_grad=True)
    I = torch.eye(20, dtype=f64)
    G, h = torch.cat([I, -I]), torch.ones(40, dtype=f64)

    def build():
        Qd = torch.diag(qw.repeat(20))
        H = 2 * (Gam.T @ Qd @ Gam + torch.exp(logr) * I)
        return 0.5 * (H + H.T), x @ (2 * (Gam.T @ Qd @ Phi).T)

    H, q = build()
    _, info = solve_qp(H.detach(), q.detach(), G, h, return_info=True)
    warm = info.active

    def fwd():
        with torch.no_grad():
            solve_qp(H.detach(), q.detach(), G, h, warm_start=warm)

    Hl, ql = H.detach().requires_grad_(), q.detach().requires_grad_()

    def fwd_bwd():  # the QP node alone: leaves H and q (the training step backpropagates once)
        torch.autograd.grad(solve_qp(Hl, ql, G, h, warm_start=warm)[:, 0].sum(), [Hl, ql])

    out = []
    for fn in (fwd, fwd_bwd):
        for _ in range(20):
            fn()
        ts = []
        for _ in range(reps):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
        out.append(statistics.median(ts))
    return out


# ----------------------------------------------------------------------------- main
def main():
    if "--peers" in sys.argv:  # the side-by-side comparison of the QP families (bench/qp_peers.py)
        return peers_main(sys.argv[1:])
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", type=int, nargs="+", default=[128, 1024])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--peers-1024", action="store_true", help="also run cvxpylayers/qpth at batch > 128")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--only", nargs="+", default=None, help="problem letters to run, e.g. a b c-condensed")
    ap.add_argument("--no-training", action="store_true")
    ap.add_argument("--floor-only", action="store_true", help="only the warm-hit floor of the training step")
    args = ap.parse_args()
    print(f"torch {torch.__version__}, float64, medians of {args.reps} (peers: fewer), load not controlled")
    for th in [] if args.no_training else args.threads:
        torch.set_num_threads(th)
        hf, hfb = warm_hit_floor()
        print(f"warm-hit floor ((b), M=128, exact active set as warm start), {th} thread(s): fwd {hf * 1e3:.3f} ms, "
              f"fwd+bwd {hfb * 1e3:.3f} ms per call; x 100 steps = {hfb * 100:.3f} s", flush=True)
    if args.floor_only:
        return
    for M in args.batches:
        data_all = problems(M)
        for name, data in data_all.items():
            key = name.split()[0].strip("()") + ("-sparse" if "sparse" in name else "-condensed" if "condensed" in name else "")
            if args.only and key not in args.only:
                continue
            H, q, G, h, E, b = data
            zref, acts = batch_reference(H, q[:8], G, h, E, None if b is None else b[:8])
            nact = float(np.mean([a.mean() for a in acts]))
            rows = []
            for th in args.threads:
                torch.set_num_threads(th)
                cands = [("e2eqp", ours, args.reps), ("proxsuite", proxsuite_fn(), max(1, args.reps // 2))]
                if th == 1 and (M <= 128 or args.peers_1024):
                    cands.append(("qpth", qpth_fn(), 1))
                    import cvxpy as cp

                    for lbl, solver in (("cvxpylayers-diffcp", None), ("cvxpylayers-Clarabel", cp.CLARABEL)):
                        try:
                            f, _ = cvxpylayers_fn(data, solver)
                            cands.append((lbl, f, 1))
                        except Exception as e:  # a peer that cannot build this problem is reported
                            print(f"  {lbl}: not run ({type(e).__name__}: {e})")
                res = {}
                for lbl, fn, reps in cands:
                    try:
                        fn(H, q[:2], G, h, E, None if b is None else b[:2])  # warm-up / compile
                        tf, z = _time(fn, data, reps, False)
                        tb, _ = _time(fn, data, reps, True)
                        res[lbl] = (tf, tb, _acc(z, zref))
                    except Exception as e:
                        print(f"  {lbl}: failed ({type(e).__name__}: {str(e)[:80]})")
                px = res.get("proxsuite")
                for lbl, (tf, tb, acc) in res.items():
                    ratio = f"{px[1] / tb:7.1f}x" if px else "   n/a"
                    rows.append(f"| {name} | {M} | {th} | {lbl} | {tf * 1e3:9.2f} | {tb * 1e3:9.2f} | {ratio} | {acc:.1e} |")
                if th == 1:
                    fl, its = _floor(data)
                    rows.append(f"| {name} | {M} | 1 | Cholesky floor ({its} factorizations) | {fl * 1e3:9.2f} | | | |")
            print(f"### {name}, batch {M}: mean fraction of constraints active {nact:.2f}, "
                  f"our gradient vs FD (rel) {_grad_fd_error(data):.1e}")
            print("| problem | M | threads | solver | fwd ms | fwd+bwd ms | proxsuite/ours (fwd+bwd) | max rel err z |")
            print("|---|---|---|---|---|---|---|---|")
            print("\n".join(rows), flush=True)
    for th in [] if args.no_training else args.threads:
        torch.set_num_threads(th)
        to = statistics.median([training_step("ours") for _ in range(3)])
        tp = training_step("proxsuite")
        print(f"training step (M=128, T=100, (b)), {th} thread(s): e2eqp {to:.3f} s, proxsuite {tp:.3f} s, ratio {tp / to:.1f}x", flush=True)


def peers_main(argv):
    """`--peers`: the side-by-side comparison (bench/qp_peers.py; the rows: bench/qp_peer_fns.py)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import qp_families as fam
    from qp_peer_fns import PEERS

    ap = argparse.ArgumentParser(description="e2eqp against its peers, interleaved (bench/qp_peers.py)")
    ap.add_argument("--peers", action="store_true")
    ap.add_argument("--batches", type=int, nargs="+", default=[128, 1024])
    ap.add_argument("--families", nargs="+", default=list(fam.FAMILIES), choices=fam.FAMILIES)
    ap.add_argument("--solvers", nargs="+", default=list(PEERS), choices=list(PEERS), help="rows (e2eqp always)")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--dtype", default="float64", choices=["float64", "float32"])
    ap.add_argument("--check", type=int, default=8, help="members checked against the exact reference")
    ap.add_argument("--seed", type=int, default=0, help="the families' data (x0, q, h, b, the random QP)")
    ap.add_argument("--n", type=int, help=f"random QP: variables (default {fam.DEFAULT_SIZES['n']})")
    ap.add_argument("--m", type=int, help=f"random QP: inequalities (default {fam.DEFAULT_SIZES['m']})")
    ap.add_argument("--p", type=int, help=f"random QP: equalities (default {fam.DEFAULT_SIZES['p']})")
    ap.add_argument("--proj-n", type=int, help=f"projection: n (default {fam.DEFAULT_SIZES['proj_n']})")
    ap.add_argument("--horizon", type=int, help="every MPC family's horizon N (default: di 20, sparse 30, chain 20)")
    ap.add_argument("--guard", type=float, default=10.0, help="skip a peer whose fwd+bwd call takes > this (s)")
    ap.add_argument("--hang", type=float, default=300.0,
                    help="end the run (exit 3, finished parts kept in --out) when one call has not returned "
                         "after this many seconds (0: wait forever); qpax hangs at random on this machine")
    ap.add_argument("--slow", type=float, default=2.0, help="a peer whose first call takes > this (s) joins ...")
    ap.add_argument("--slow-reps", type=int, default=3, help="... only this many repetitions")
    ap.add_argument("--slow-max-batch", type=int, default=128, help="qpth, cvxpylayers: only at B <= this")
    ap.add_argument("--verbose", action="store_true", help="every timed call on stderr (to find a hang)")
    ap.add_argument("--out", help="write the summary here (Markdown) and its rows next to it (.json)")
    ap.add_argument("--training-step", action="store_true", help="also bench/train_step_peers.py on chain_hard")
    for k, v in (("M", 128), ("T", 100), ("reps", 5)):  # the training step's size and repetitions
        ap.add_argument(f"--train-{k}", type=int, default=v)
    args = ap.parse_args(argv)
    if args.solvers[0] != "e2eqp":
        args.solvers = ["e2eqp"] + [s for s in args.solvers if s != "e2eqp"]
    import qp_peers
    qp_peers.run(args)


if __name__ == "__main__":
    main()
