"""One training step of a closed-loop MPC policy through e2eqp and through moreau, side by side.

    PYTHONPATH=. python bench/train_step_peers.py [--M 128] [--T 100] [--reps 5] [--box 0.6]

Two problems, both with H, G shared and fixed (moreau takes P and A as constants), θ entering
only the linear term, float64, 1 thread:

- chain_hard: the condensed spring-chain MPC of `qp_families._chain` (6 states, 2 inputs,
  N = 20, |u| ≤ 1, |position| ≤ 1.2 on every predicted step: 40 variables, 200 dense rows);
- di_mpc: the condensed double-integrator MPC of `qp_families.make("di_mpc")` (N = 20, |u| ≤ 1,
  bounds only), the sanity row.

Policy: q_t = F_θ x_t with F_θ = 2 Γᵀ blkdiag(diag(e^θ))_N Φ (θ ∈ R^nx, a learned log-weight of
the state cost in the linear term; θ = 0 gives the nominal MPC, whose H uses Q = I), h_t = h0 +
G_x x_t (the predicted-position rows move with the state; constant for di_mpc), u_t = the first
input of z*(x_t). Plant: x_{t+1} = A x_t + B u_t + w_t, w_t a fixed seeded disturbance (0.01 ·
N(0, 1) per state). Loss: mean over the M rollouts of Σ_t x_tᵀ Q x_t + u_tᵀ R u_t (Q = I,
R = 0.1 I). One training step = the rollout (T QP calls) + loss.backward() w.r.t. θ.

Each repetition runs the e2eqp step, then the moreau step (interleaved); medians of --reps
after one warm-up step per solver. The warm-up step is also the check: e2eqp with
return_info (status SOLVED on every member and step), moreau's per-member status on every
step; the loss and ∇θ of both are compared (relative difference). Initial states (seeded): chain
positions uniform in [-box, box], velocities in [-vbox, vbox]; DI position in [-3, 3], velocity
in [-1, 1]; for the chain, the first M of 8M seeded candidates whose whole
nominal rollout (θ = 0, their own disturbance) has every QP solved by e2eqp are kept (the MPC
is not recursively feasible: from some feasible starts a later QP is not); moreau's status in
the check step confirms it independently.
Writes bench/train_step_peers.json and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from qp_peers import set_threads  # noqa: E402


def problem(name, M, box, vbox=None, seed=0):
    import qp_families as fam
    import torch

    f64 = torch.float64
    N = 20
    if name == "chain_hard":
        A, B = fam.spring_chain()
        nx, nu = 6, 2
    else:
        A, B = fam.double_integrator()
        nx, nu = 2, 1
    Q, R = torch.eye(nx, dtype=f64), 0.1 * torch.eye(nu, dtype=f64)
    H, F, Phi, Gam = fam._condensed_cost(A, B, N, Q, R)
    nU = N * nu
    I = torch.eye(nU, dtype=f64)
    Gu = torch.cat([I, -I])
    if name == "chain_hard":
        S = torch.zeros(3 * N, 6 * N, dtype=f64)
        for k in range(N):
            S[3 * k:3 * k + 3, 6 * k:6 * k + 3] = torch.eye(3, dtype=f64)
        P = S @ Gam
        G = torch.cat([Gu, P, -P])
        SP = S @ Phi
        h0 = torch.cat([torch.ones(2 * nU, dtype=f64), torch.full((6 * N,), 1.2, dtype=f64)])
        Gx = torch.cat([torch.zeros(2 * nU, nx, dtype=f64), -SP, SP])
    else:
        G = Gu
        h0 = torch.ones(2 * nU, dtype=f64)
        Gx = torch.zeros(2 * nU, nx, dtype=f64)
    g = torch.Generator().manual_seed(seed)
    x0 = (torch.rand(M, nx, generator=g, dtype=f64) * 2 - 1) * box
    if vbox is not None:
        x0[:, nx // 2:] *= vbox / box
    return dict(A=A, B=B, Q=Q, R=R, H=H, G=G, h0=h0, Gx=Gx, Phi=Phi, Gam=Gam, N=N, nx=nx, nu=nu, x0=x0,
                moves_h=name == "chain_hard")


def feasible_starts(pb, M, T, box, vbox, noise, seed=0, factor=8):
    """The first M of factor·M seeded candidate initial states whose whole nominal (θ = 0)
    closed-loop rollout has every QP solved by e2eqp (status SOLVED); their disturbances.
    (The MPC is not recursively feasible: from some feasible starts a later QP is not.)"""
    import torch

    from e2eqp_cli.qp import SOLVED, solve_qp

    f64 = torch.float64
    nx, nu, K = pb["nx"], pb["nu"], factor * M
    g = torch.Generator().manual_seed(seed)
    x = (torch.rand(K, nx, generator=g, dtype=f64) * 2 - 1) * box
    if vbox is not None:
        x[:, nx // 2:] *= vbox / box
    x0 = x.clone()
    W = noise * torch.randn(T, K, nx, generator=torch.Generator().manual_seed(seed + 7), dtype=f64)
    F = 2 * (pb["Gam"].T @ pb["Phi"])
    ok = torch.ones(K, dtype=torch.bool)
    with torch.no_grad():
        for t in range(T):
            z, info = solve_qp(pb["H"], x @ F.T, pb["G"], pb["h0"] + x @ pb["Gx"].T, return_info=True)
            ok &= info.status == SOLVED
            x = x @ pb["A"].T + z[:, :nu] @ pb["B"].T + W[t]
    idx = ok.nonzero().flatten()
    if len(idx) < M:
        raise SystemExit(f"only {len(idx)} of {K} candidate starts keep every QP feasible; shrink --box/--vbox")
    idx = idx[:M]
    return x0[idx], W[:, idx].contiguous(), len(ok.nonzero()) / K


def make_solvers(pb, M):
    """f(q, h) -> (z, statuses-ok bool) for e2eqp and for moreau (h per member)."""
    import moreau
    import torch
    from moreau.torch import Solver

    from e2eqp_cli.qp import SOLVED, solve_qp

    H, G = pb["H"], pb["G"]
    n, m = H.shape[0], G.shape[0]

    def ours(q, h, check=False):
        if check:
            z, info = solve_qp(H, q, G, h, return_info=True)
            return z, bool((info.status == SOLVED).all())
        return solve_qp(H, q, G, h), None

    ro = lambda r, c: torch.arange(0, r * c + 1, c)
    ci = lambda r, c: torch.arange(c).repeat(r)
    s = Solver(n, m, ro(n, n), ci(n, n), ro(m, n), ci(m, n), moreau.Cones(num_zero_cones=0, num_nonneg_cones=m),
               settings=moreau.Settings(device="cpu", batch_size=M, enable_grad=True))
    Pv, Av = H.reshape(-1).contiguous(), G.reshape(-1).contiguous()
    seen = set()

    def theirs(q, h, check=False):
        z = s.solve(Pv, Av, q, h).x
        if check:
            st = [str(x) for x in s._info.status]
            seen.update(st)
            return z, all("solved" == x.lower().split(".")[-1] for x in st)
        return z, None

    return {"e2eqp": ours, "moreau": theirs}, str(s._settings.solver), seen


def step(pb, f, T, W, check=False):
    """One training step: rollout + backward. Returns (loss, grad θ, all solved, t_fwd, t_total)."""
    import torch

    nx, nu, N = pb["nx"], pb["nu"], pb["N"]
    A, B, Q, R, Phi, Gam = pb["A"], pb["B"], pb["Q"], pb["R"], pb["Phi"], pb["Gam"]
    t0 = time.perf_counter()
    theta = torch.zeros(nx, dtype=torch.float64, requires_grad=True)
    Qt = torch.block_diag(*[torch.diag(theta.exp())] * N)
    F = 2 * (Gam.T @ Qt @ Phi)  # (nU, nx), θ-dependent
    x = pb["x0"]
    L = 0.0
    ok = True
    zs = []
    h_const = pb["h0"].expand(x.shape[0], -1).contiguous()
    for t in range(T):
        q = x @ F.T
        h = pb["h0"] + x @ pb["Gx"].T if pb["moves_h"] else h_const
        z, good = f(q, h, check)
        if check:
            ok &= good
            zs.append((q.detach(), h.detach(), z.detach()))
        u = z[:, :nu]
        L = L + (x @ Q * x).sum(1) + (u @ R * u).sum(1)
        x = x @ A.T + u @ B.T + W[t]
    L = L.mean()
    t1 = time.perf_counter()
    L.backward()
    t2 = time.perf_counter()
    return float(L.detach()), theta.grad.clone(), ok, t1 - t0, t2 - t0, zs


def run(M=128, T=100, reps=5, problems=("chain_hard", "di_mpc"), box=1.0, vbox=2.5, di_box=(3.0, 1.0)):
    """The interleaved training-step comparison; returns one dict per problem."""
    set_threads(1)
    import torch

    torch.set_num_threads(1)
    rows = []
    for name in problems:
        rows.append(_one(name, M, T, reps, box if name == "chain_hard" else 1.0, vbox, di_box))
        r = rows[-1]
        print(json.dumps({k: r[k] for k in ("problem", "e2eqp_s", "moreau_s", "ratio", "loss_rel_diff",
                                            "grad_rel_diff", "all_solved_e2eqp", "all_solved_moreau")}
                         | {k: r["worst_z_diff"][k] for k in ("step", "member", "rel_z_diff", "member_steps_z_diff_gt_1e-9")}),
              file=sys.stderr, flush=True)
    return rows


def _one(name, M, T, reps, box, vbox, di_box):
    import torch

    pb = problem(name, M, box, vbox if name == "chain_hard" else None)
    if name == "di_mpc":
        pb["x0"] = pb["x0"] * torch.tensor(di_box, dtype=torch.float64)
    W = 0.01 * torch.randn(T, M, pb["nx"], generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    kept = None
    if name == "chain_hard":
        pb["x0"], W, kept = feasible_starts(pb, M, T, box, vbox, 0.01)
    solvers, moreau_solver, seen = make_solvers(pb, M)
    chk = {}
    for lbl, f in solvers.items():  # warm-up = check
        chk[lbl] = step(pb, f, T, W, check=True)
    frac_pos = _active_position_fraction(pb, T, W) if name == "chain_hard" else None
    times = {lbl: ([], []) for lbl in solvers}
    for _ in range(reps):
        for lbl, f in solvers.items():
            L, g, _, tf, tt, _ = step(pb, f, T, W)
            times[lbl][0].append(tf)
            times[lbl][1].append(tt)
    (Lo, go, oko, *_, zo), (Lm, gm, okm, *_, zm) = chk["e2eqp"], chk["moreau"]
    # per-step solution agreement along the (θ = 0) check rollouts; the worst member's QP
    dz = torch.stack([((a[2] - b[2]).abs().amax(1) / (1 + b[2].abs().amax(1))) for a, b in zip(zo, zm)])
    tw, iw = divmod(int(dz.argmax()), dz.shape[1])
    worst = {"step": tw, "member": iw, "rel_z_diff": float(dz.max()),
             "member_steps_z_diff_gt_1e-9": int((dz > 1e-9).sum()),
             "q": zo[tw][0][iw].tolist(), "h": zo[tw][1][iw].tolist(),
             "z_e2eqp": zo[tw][2][iw].tolist(), "z_moreau": zm[tw][2][iw].tolist()}
    med = {lbl: (statistics.median(a), statistics.median(b)) for lbl, (a, b) in times.items()}
    return {"problem": name, "M": M, "T": T, "box": [box, vbox] if name == "chain_hard" else list(di_box),
            "e2eqp_s": med["e2eqp"][1], "e2eqp_rollout_s": med["e2eqp"][0],
            "moreau_s": med["moreau"][1], "moreau_rollout_s": med["moreau"][0],
            "ratio": med["moreau"][1] / med["e2eqp"][1],
            "loss_e2eqp": Lo, "loss_moreau": Lm, "loss_rel_diff": abs(Lo - Lm) / abs(Lm),
            "grad_e2eqp": go.tolist(), "grad_moreau": gm.tolist(),
            "grad_rel_diff": float((go - gm).abs().max() / gm.abs().max()),
            "all_solved_e2eqp": oko, "all_solved_moreau": okm, "moreau_statuses": sorted(seen),
            "moreau_solver": moreau_solver, "fraction_of_candidate_starts_kept": kept,
            "frac_member_steps_with_active_position_row": frac_pos,
            "raw_s": {k: v[1] for k, v in times.items()}, "worst_z_diff": worst, "reps": reps}


def _active_position_fraction(pb, T, W):
    """Member-steps of the e2eqp rollout with an active position row (how state-bounded it is)."""
    import torch

    from e2eqp_cli.qp import solve_qp

    x, nU, hits, steps = pb["x0"], pb["N"] * pb["nu"], 0, 0
    F = 2 * (pb["Gam"].T @ pb["Phi"])
    with torch.no_grad():
        for t in range(T):
            z, info = solve_qp(pb["H"], x @ F.T, pb["G"], pb["h0"] + x @ pb["Gx"].T, return_info=True)
            hits += int(info.active[:, 2 * nU:].any(1).sum())
            steps += x.shape[0]
            x = x @ pb["A"].T + z[:, :pb["nu"]] @ pb["B"].T + W[t]
    return hits / steps


def table(rows):
    """The Markdown table of `run`'s rows."""
    out = ["| problem | e2eqp s (rollout / total) | moreau s (rollout / total) | moreau/e2eqp | loss rel. diff "
           "| ∇θ rel. diff | max z rel. diff (member-steps > 1e-9) | all QPs solved (e2eqp / moreau) | member-steps with an active position row |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        fp = "–" if r["frac_member_steps_with_active_position_row"] is None else \
            f"{100 * r['frac_member_steps_with_active_position_row']:.1f} %"
        out.append(f"| {r['problem']} | {r['e2eqp_rollout_s']:.3f} / {r['e2eqp_s']:.3f} | {r['moreau_rollout_s']:.3f} / "
                   f"{r['moreau_s']:.3f} | **{r['ratio']:.1f}** | {r['loss_rel_diff']:.1e} | {r['grad_rel_diff']:.1e} | "
                   f"{r['worst_z_diff']['rel_z_diff']:.1e} ({r['worst_z_diff']['member_steps_z_diff_gt_1e-9']}) | "
                   f"{r['all_solved_e2eqp']} / {r['all_solved_moreau']} | {fp} |")
    return "\n".join(out)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--M", type=int, default=128)
    ap.add_argument("--T", type=int, default=100)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--box", type=float, default=1.0, help="initial positions and velocities uniform in [-box, box]")
    ap.add_argument("--vbox", type=float, default=2.5, help="chain: initial velocities uniform in [-vbox, vbox]")
    ap.add_argument("--di-box", type=float, nargs=2, default=[3.0, 1.0], help="DI: position, velocity half-widths")
    ap.add_argument("--problems", nargs="+", default=["chain_hard", "di_mpc"])
    ap.add_argument("--out", default=str(Path(__file__).with_name("train_step_peers.json")))
    args = ap.parse_args()
    rows = run(args.M, args.T, args.reps, args.problems, args.box, args.vbox, tuple(args.di_box))
    import moreau
    import torch

    meta = {"machine": f"{platform.machine()} {os.cpu_count()} logical CPUs", "python": platform.python_version(),
            "torch": torch.__version__, "moreau": moreau.__version__, "threads": 1, "dtype": "float64",
            "reps": args.reps}
    Path(args.out).write_text(json.dumps({"meta": meta, "results": rows}, indent=2) + "\n")
    print(f"torch {torch.__version__}, moreau {moreau.__version__}, float64, 1 thread, M = {args.M}, T = {args.T}, "
          f"medians of {args.reps} interleaved steps after a warm-up")
    print(table(rows))


if __name__ == "__main__":
    main()
