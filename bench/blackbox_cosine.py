"""How many ES / SPSA pairs the gradient estimate needs: the cosine between the estimate and the
analytic gradient of the same rollout loss (projection QP, d = 21, on our pendulum with a CVaR
over 8 rollouts, T = 20; the fixture of tests/train/test_gradients.py), over 10 seeds per count,
against the prediction (1 + (d + 1)/n)^(-1/2) (ES) and (1 + (d − 1)/n)^(-1/2) (SPSA).

    python bench/blackbox_cosine.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "train"))

import test_gradients as tg  # noqa: E402


def main() -> None:
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    exp, batch = tg._setup(tg.load_spec(text=tg.PENDULUM_PROJECTION), B=8, T=20)
    g = tg._analytic(exp, batch, 20)
    d = g.numel()
    print(f"d = {d}; cosine(estimate, analytic) over 10 seeds (σ = c = 1e-4, shaping none)")
    print("| pairs n | n/(d+1) | ES predicted | ES median | ES min | SPSA predicted | SPSA median | SPSA min |")
    print("|---|---|---|---|---|---|---|---|")
    for n in (11, 22, 44, 88, 110, 132, 176, 264):
        es = [tg.cosine(tg._estimate(exp, batch, 20, {"kind": "es", "pairs": n, "sigma": 1e-4, "shaping": "none"}, seed=s), g) for s in range(10)]
        sp = [tg.cosine(tg._estimate(exp, batch, 20, {"kind": "spsa", "pairs": n, "c": 1e-4}, seed=s), g) for s in range(10)]
        print(f"| {n} | {n / (d + 1):.0f} | {1 / np.sqrt(1 + (d + 1) / n):.3f} | {np.median(es):.3f} | {min(es):.3f} | "
              f"{1 / np.sqrt(1 + (d - 1) / n):.3f} | {np.median(sp):.3f} | {min(sp):.3f} |")


if __name__ == "__main__":
    main()
