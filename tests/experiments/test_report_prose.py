"""REPORT prose is rendered from the resolved specs: change a spec value (as --set does) and the
sentence that states it changes; no setup number is a literal in the text."""

from __future__ import annotations

from pathlib import Path

import torch

from e2eqp_cli.experiments import prose, quadrotor, robust
from e2eqp_cli.reproduce import Context

ROBUST = ("di_h2", "di_hinf", "di_entropic", "di_robust_hinf")


def _robust_notes(extra: dict[str, list[str]], quick: bool = False) -> str:
    ctx = Context(out_dir=Path("."), quick=quick, force=False)
    ov = robust._quick_overrides if quick else (lambda n: [])
    specs = {n: ctx.load(f"{n}.yaml", ov(n) + extra.get(n, [])).spec for n in ROBUST}
    return robust.setting_notes(specs, quick, len(robust._betas(specs["di_entropic"], quick)))


def test_robust_setup_prose_follows_the_specs():
    base = _robust_notes({})
    assert "N = 10," in base and "M = 64 " in base and "3×3 plant grid (grid sampling)" in base
    assert "b ∈ [0.7, 1.3], c ∈ [0, 0.5]" in base and "80 (di_h2)" in base
    extra = {n: ["policy.horizon=7"] for n in ROBUST}
    for n in ("di_h2", "di_hinf", "di_robust_hinf"):
        extra[n].append("disturbance.n_frequencies=33")
    extra["di_robust_hinf"] += ["train.plants=4", "plant.randomize.input_gain={uniform: [0.8, 1.2]}"]
    extra["di_entropic"] += ["train.rollouts=5", "objective.loss.Q=[2.0, 0.5]"]
    changed = _robust_notes(extra)
    assert "N = 7," in changed and "N = 10" not in changed
    assert "M = 33 " in changed and "M = 64" not in changed
    assert "4×4 plant grid" in changed and "b ∈ [0.8, 1.2]" in changed
    assert "from 5 fixed initial states" in changed and "Q = diag(2, 0.5)" in changed
    # one spec differing from the others is named
    mixed = _robust_notes({"di_hinf": ["policy.horizon=12"]})
    assert "N = 10 (di_h2), 12 (di_hinf), 10 (di_entropic), 10 (di_robust_hinf)" in mixed


def test_robust_quick_budget_is_the_quick_specs():
    quick = _robust_notes({}, quick=True)
    assert quick.count("Quick budget: 15 iterations, 3 β values") == 1 and "M = 17 " in quick
    assert "2×2 plant grid" in quick
    assert "Quick budget: 9 iterations" in _robust_notes({n: ["train.iterations=9"] for n in ROBUST}, quick=True)


def test_quadrotor_setup_prose_follows_the_spec():
    ctx = Context(out_dir=Path("."), quick=False, force=False)
    base = quadrotor.setting_notes(ctx.load("quadrotor_learned.yaml").spec)
    assert "m = 0.032 kg" in base and "2 mm mocap noise" in base and "a 5 m/s wind" in base
    assert "target p* = (1.9, 0, 0) m" in base
    ch = quadrotor.setting_notes(ctx.load("quadrotor_learned.yaml", [
        "plant.params.mass=0.04", "estimator.measurement_noise=0.005", "eval.disturbance.speed=4.0",
        "policy.reference=[1.5, 0.0, 0.0, 0.0, 0.0, 0.0]"]).spec)
    assert "m = 0.04 kg" in ch and "5 mm mocap noise" in ch and "a 4 m/s wind" in ch
    assert "target p* = (1.5, 0, 0) m" in ch and "0.032" not in ch


def test_thread_sentence_is_the_setting_in_force():
    n = torch.get_num_threads()
    try:
        torch.set_num_threads(3)
        assert "with 3 torch intra-op threads" in prose.threads()
        torch.set_num_threads(1)
        assert "with 1 torch intra-op thread " in prose.threads()
    finally:
        torch.set_num_threads(n)


def test_prose_formatting():
    from e2eqp_cli.config.types import Distribution

    assert prose.dist(Distribution(kind="uniform", args=(-1.0, 1.0)), "m") == "U[−1, 1] m"
    assert prose.dist(Distribution(kind="constant", args=(5.0,)), "m/s") == "5 m/s"
    assert prose.vector([1.0, 0.1]) == "diag(1, 0.1)" and prose.vector(2.0) == "2"
    assert prose.grid(3, 2) == "3×3" and prose.one_or_each({"a": 1, "b": 1}) == "1"
    assert prose.num(1e-9) == "1e−9" and prose.num(1e6) == "1e6" and prose.num(-0.5) == "−0.5"
