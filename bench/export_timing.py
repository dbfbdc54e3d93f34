"""Per-call time of an exported C library (issue 17): the harness run REPS times over the same
10,000 seeded observations; prints the raw median / p99 / max over all calls and, per observation,
the minimum over the repetitions (what remains when preemption by other processes drops out).

    python bench/export_timing.py RUN CDIR [REPS]

RUN: the run directory; CDIR: its `e2eqp export --to c` directory after a check (it holds the
compiled harness_f64 / harness_f32, e.g. OUT/<run>_c of bench/export_targets.py).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np
import torch


def main(run: str, cdir: Path, reps: int) -> None:
    from e2eqp_cli.export.check import observations, run_harness
    from e2eqp_cli.export.extract import load_run

    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    exp, _, _ = load_run(Path(run))
    obs = observations(exp, 10000, 0)
    name = Path(run).parent.name
    with tempfile.TemporaryDirectory() as tmp:
        for tag in ("f64", "f32"):
            T = np.stack([run_harness(cdir / f"harness_{tag}", obs, exp.policy.nu, Path(tmp))[1] for _ in range(reps)]) / 1e3
            m = T.min(0)
            print(f"| {name} | {tag} | {np.median(T):.2f} | {np.percentile(T, 99):.1f} | {T.max():.1f} | "
                  f"{np.median(m):.2f} | {np.percentile(m, 99):.1f} | {m.max():.1f} |", flush=True)


if __name__ == "__main__":
    print("| run | build | raw µs median | raw µs p99 | raw µs max | min-of-n µs median | min-of-n µs p99 | min-of-n µs max |")
    print("|---|---|---|---|---|---|---|---|")
    main(sys.argv[1], Path(sys.argv[2]), int(sys.argv[3]) if len(sys.argv) > 3 else 5)
