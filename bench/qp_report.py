"""Tables and the results files of the side-by-side QP benchmark (bench/qp_peers.py).

`summary` is the one table of a run (family × B rows; e2eqp's fwd and fwd+bwd, each peer's
fwd+bwd and its ratio to e2eqp, z and gradient errors of e2eqp and of each peer) plus the
training-step row and how long each part took; `write` puts it in a Markdown file and the rows
in a JSON file next to it (same stem, .json).
"""

from __future__ import annotations

import json
import os
import platform
import sys
from pathlib import Path

#: the row a peer's ratio is taken against (the 2-thread rows against e2eqp at 2 threads)
BASE = {"proxsuite-omp2": "e2eqp-2t"}


def _versions():
    from importlib import metadata

    out = {}
    for pkg in ("torch", "numba", "moreau", "qpax", "jax", "proxsuite", "qpth", "cvxpylayers", "diffcp", "clarabel"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def meta(args, sizes, parts):
    return {"command": " ".join(sys.argv), "machine": f"{platform.machine()}, {os.cpu_count()} logical CPUs",
            "python": platform.python_version(), "versions": _versions(), "threads": args.threads,
            "dtype": args.dtype, "reps": args.reps, "check_members": args.check, "seed": args.seed,
            "sizes": sizes, "guard_s": args.guard, "slow_s": args.slow, "slow_reps": args.slow_reps,
            "slow_max_batch": args.slow_max_batch, "parts_s": dict(parts)}


def _e(x):
    return f"{x:.0e}" if x is not None else "–"


def _e1(x):
    return f"{x:.1e}" if x is not None else "–"


def family_table(rows):
    r0 = rows[0]
    head = (f"\n### {r0['family']}, B = {r0['B']}: n = {r0['n']}, m = {r0['m']}, p = {r0['p']}, "
            f"mean fraction of inequalities active {r0['frac_active']:.2f}"
            + (f"; {r0['degenerate']} of the {r0['checked']} checked members degenerate (no gradient exists: "
               "grad err over the others)" if r0.get("degenerate") else "") + "\n"
            "| solver | fwd ms | fwd+bwd ms | peer/base (fwd+bwd) | z err | grad err | cpu/wall | reps | note |\n"
            "|---|---|---|---|---|---|---|---|---|")
    by = {r["solver"]: r for r in rows}
    out = [head]
    for r in rows:
        if "fwdbwd_ms" not in r:
            out.append(f"| {r['solver']} | – | – | – | – | – | – | 0 | {r['note']} |")
            continue
        base = by.get(BASE.get(r["solver"], "e2eqp"), {})
        ratio = f"{r['fwdbwd_ms'] / base['fwdbwd_ms']:.2f} (vs {base['solver']})" if "fwdbwd_ms" in base else "n/a"
        out.append(f"| {r['solver']} | {r['fwd_ms']:.2f} | {r['fwdbwd_ms']:.2f} | {ratio} | {r['z_err']:.1e} | "
                   f"{_e1(r['grad_err'])} | {r['cpu_per_wall']:.2f} | {r['reps']} | {r['note']} |")
    return "\n".join(out)


def _cell(r, base):
    if r is None:
        return "–", "–"
    if "fwdbwd_ms" not in r:
        return "skipped" if r["note"].startswith("skipped") else "failed", "–"
    ratio = f" (**{r['fwdbwd_ms'] / base['fwdbwd_ms']:.1f}×**)" if base and "fwdbwd_ms" in base else ""
    return f"{r['fwdbwd_ms']:.1f}{ratio}", f"{_e(r['z_err'])} / {_e(r['grad_err'])}"


def summary(rows, solvers, train, meta):
    """The run's one table (Markdown): family × B rows."""
    peers = [s for s in solvers if s != "e2eqp"]
    m = meta
    lines = [f"## QP peers, side by side ({m['dtype']}, {m['threads']} thread(s), medians of ≤ {m['reps']} "
             f"interleaved repetitions, seed {m['seed']})", "",
             f"Command: `{m['command']}`; machine {m['machine']}; sizes {m['sizes']}.",
             "Times are fwd+bwd ms; (k×) = peer time / e2eqp time (proxsuite-omp2: / e2eqp-2t); "
             "err = z err / grad err (max over the first "
             f"{m['check_members']} members, ‖·‖∞ / (1 + ‖ref‖∞), against the exact active-set reference; the grad err skips degenerate members, where no gradient "
             "exists: weakly active rows or dependent active rows, judged by tight Clarabel). "
             f"skipped = over the {m['guard_s']:g} s per-call guard or over --slow-max-batch "
             f"{m['slow_max_batch']} (the per-family tables give the reason).", ""]
    head = ["family", "B", "e2eqp fwd", "e2eqp fwd+bwd", "e2eqp err"]
    for p in peers:
        head += [p, f"{p} err"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    keys = []
    for r in rows:
        if (r["family"], r["B"]) not in keys:
            keys.append((r["family"], r["B"]))
    for fam, B in keys:
        by = {r["solver"]: r for r in rows if r["family"] == fam and r["B"] == B}
        o = by.get("e2eqp", {})
        d = o.get("degenerate", 0)
        cells = [fam + (f" ({d} of {o['checked']} degenerate)" if d else ""), str(B)] + ([f"{o['fwd_ms']:.2f}", f"{o['fwdbwd_ms']:.2f}", f"{_e(o['z_err'])} / {_e(o['grad_err'])}"]
                                 if "fwdbwd_ms" in o else ["–", "–", "–"])
        for p in peers:
            cells += list(_cell(by.get(p), by.get(BASE.get(p, "e2eqp"))))
        lines.append("| " + " | ".join(cells) + " |")
    notes = sorted({f"{r['solver']}: {r['note']}" for r in rows if r["note"] and "fwdbwd_ms" in r
                    and not r["solver"].startswith("qpax")})
    qpax = [f"{r['family']} B={r['B']} {r['solver']} {r['note'].split(', ')[-1]}" for r in rows
            if r["solver"].startswith("qpax") and "compile" in r["note"]]
    lines += ["", "Peer settings: " + "; ".join(notes) + "." if notes else ""]
    if qpax:
        lines += ["", "qpax compile time (not in the medians): " + "; ".join(qpax) + "."]
    if train:
        import train_step_peers

        lines += ["", "Training step (bench/train_step_peers.py: M = "
                  f"{train[0]['M']}, T = {train[0]['T']}, state-bounded chain MPC, e2eqp vs moreau, 1 thread, "
                  f"medians of {train[0]['reps']} interleaved steps):", "", train_step_peers.table(train)]
    lines += ["", "Time of each part (s): " + "; ".join(f"{k} {v:.0f}" for k, v in m["parts_s"].items()) + "."]
    return "\n".join(lines) + "\n"


def json_path(out):
    return str(Path(out).with_suffix(".json"))


def write(out, text, rows, train, meta):
    Path(out).write_text(text)
    Path(json_path(out)).write_text(json.dumps({"meta": meta, "rows": rows, "training_step": train}, indent=2) + "\n")
