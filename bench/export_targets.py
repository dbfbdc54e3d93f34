"""The done-when measurements of `e2eqp export` (issue 17) on trained runs; writes a markdown
table to stdout and every check.json under OUT.

    python bench/export_targets.py OUT RUN [RUN ...]      (alone on the machine: it times the C code)
    EXPORT_TARGETS=c python bench/export_targets.py ...   # the C rows only

For each run: `--to c` (float64 and float32 builds, 10,000 seeded observations, per-call time
from the harness, 4 closed-loop rollouts of the evaluation horizon driven by the C library),
`--to json` (the numpy evaluation), and `--to onnx` for projection/mlp runs.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import torch

TARGETS = tuple(os.environ.get("EXPORT_TARGETS", "c,json,onnx").split(","))


def main(out: Path, runs: list[str]) -> None:
    from e2eqp_cli.export import export_run

    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    rows = []
    for run in runs:
        name = Path(run).parent.name
        structure = None
        for to in TARGETS:
            if to == "onnx" and structure not in ("projection", "mlp"):
                continue
            rep = export_run(Path(run), to, out / f"{name}_{to}", n_check=10000, seed=0, closed_loop_members=4)
            structure = rep["structure"]
            for key, r in rep.items():
                if not (isinstance(r, dict) and "max_abs_du" in r and "n" in r):
                    continue
                cl = r.get("closed_loop", rep.get("closed_loop", {}))
                t = r.get("us_per_call", {})
                rows.append([name, rep["structure"], rep["estimator"], key, f"{r['max_abs_du']:.2e}", f"{r['max_rel_du']:.2e}",
                             f"{cl.get('max_rel_dx', float('nan')):.2e}",
                             f"{cl.get('along_torch_trajectory', {}).get('max_abs_du', float('nan')):.2e}",
                             f"{t['median']:.2f}" if t else "", f"{t['p99']:.1f}" if t else "", f"{t['max']:.1f}" if t else ""])
            print(f"done {name} {to} ({rep['check_wall_s']:.0f} s)", file=sys.stderr, flush=True)
    head = ["run", "structure", "estimator", "target", "max abs Δu", "max rel Δu", "closed loop max rel Δx",
            "Δu along torch traj", "µs median", "µs p99", "µs max"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in rows:
        print("| " + " | ".join(r) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2:])
