"""Spec -> experiment wiring that needs more than one section."""

from pathlib import Path

import numpy as np
import torch

from e2eqp_cli import baselines
from e2eqp_cli.assemble import build_experiment
from e2eqp_cli.config import load_spec

ROOT = Path(__file__).resolve().parents[1]


def test_lmi_gain_over_the_spec_family_equals_the_baseline_on_its_vertices():
    exp = build_experiment(load_spec(ROOT / "tests" / "assets" / "di_lmi_gain.yaml"))
    K = -exp.policy(torch.eye(2, dtype=torch.float64))[0].T.detach().numpy()
    plants = [(A, B) for A, B, _ in (baselines.double_integrator(b, c, 0.1) for b in (0.7, 1.3) for c in (0.0, 0.5))]
    Bw = baselines.double_integrator(1.0, 0.0, 0.1)[2]
    K_ref, gamma = baselines.lmi_hinf_family(plants, Bw, np.eye(2), np.eye(1))
    np.testing.assert_allclose(K, K_ref, rtol=1e-6)
    assert 1.4 < gamma < 1.7
