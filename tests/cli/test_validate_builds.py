"""`e2eqp validate` means "will train": it builds everything `train` builds (plant, policy,
estimator, loss, eval metrics, every sweep point) without a rollout, and refuses the
meaningless with the file, the field and its YAML line (exit 2, no traceback). One real
subprocess runs every bad-input class at once (one spec file each)."""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from e2eqp_cli.config import load_spec
from e2eqp_cli.errors import SpecError

ROOT = Path(__file__).resolve().parents[2]

BASE = """name: bad
plant:
  kind: double_integrator
  params: {dt: 0.1}
initial_state:
  states: {position: {uniform: [-1, 1]}}
disturbance: {kind: gaussian, std: 0.1}
policy:
  structure: mpc
  horizon: 5
  cost: {Q: [1.0, 1.0], R: 1.0, P: [1.0, 1.0]}
objective:
  horizon: 20
  loss: {kind: quadratic, Q: 1.0, R: 0.1}
train: {iterations: 2, rollouts: 4}
eval: {fleet: 8}
"""

# name -> (text replacement (old, new) on BASE, regex the error paragraph must match)
CASES = {
    "cost_q_length": (("Q: [1.0, 1.0], R", "Q: [1.0, 1.0, 1.0], R"), r"policy\.cost\.Q \(line 11\): .*length 3.*expected 2"),
    "learn_unknown": (("horizon: 5\n", "horizon: 5\n  learn: [S]\n"), r"policy\.learn \(line 11\): `S` is not a parameter of the mpc policy"),
    "metric_unknown": (("eval: {fleet: 8}", "eval: {fleet: 8, metrics: [landin]}"), r"eval\.metrics\[0\] \(line 16\): unknown metric `landin`.*Did you mean `landing`"),
    "operating_point": (("horizon: 5\n", "horizon: 5\n  model: {operating_point: hover}\n"), r"policy\.model\.operating_point \(line 11\): unknown operating point `hover`"),
    "reduced_unknown": (("horizon: 5\n", "horizon: 5\n  model: {reduced: rigid}\n"), r"policy\.model\.reduced \(line 11\): .*no reduced models"),
    "std_length": (("std: 0.1", "std: [0.1, 0.2]"), r"disturbance\.std \(line 7\): expected 1 values"),
    "std_negative": (("std: 0.1", "std: -0.1"), r"disturbance\.std \(line 7\): a standard deviation is >= 0"),
    "loss_q_length": (("Q: 1.0, R: 0.1", "Q: [1, 2, 3, 4, 5], R: 0.1"), r"objective\.loss\.Q \(line 14\): expected a scalar, a diagonal of 2 values.*got 5"),
    "discard": (("R: 0.1}", "R: 0.1, discard: 20}"), r"objective\.loss\.discard \(line 14\): 20 must be less than objective\.horizon \(20\)"),
    "duplicate_key": (("train: {iterations: 2", "seed: 1\nseed: 2\ntrain: {iterations: 2"), r"duplicate key `seed` at line 16 \(first at line 15\)"),
    "string_number": (("train: {iterations: 2", "seed: \"5\"\ntrain: {iterations: 2"), r"seed \(line 15\): Input should be a valid integer \(given: '5'\)"),
    "bool_number": (("train: {iterations: 2", "seed: true\ntrain: {iterations: 2"), r"seed \(line 15\): Input should be a valid integer \(given: True\)"),
    "zero_direction": (("disturbance: {kind: gaussian, std: 0.1}", "disturbance: {kind: sinusoid_bank, n_frequencies: 4, direction: [0.0]}"), r"disturbance\.direction \(line 7\): a zero direction"),
    "dt_overflow": (("params: {dt: 0.1}", "params: {dt: 1.0e+300}"), r"plant\.params \(line 4\): .*failed numerically"),
    "fleet_memory": (("eval: {fleet: 8}", "eval: {fleet: 1000000000000}"), r"eval\.fleet \(line 16\): an evaluation fleet of 1000000000000 rollouts .* needs about .* GiB, more than this machine"),
    "horizon_memory": (("horizon: 5\n", "horizon: 1000000\n"), r"policy \(line 8\): the mpc policy's QP .* needs about .* GiB"),
    "sweep_point": (("eval: {fleet: 8}", "eval: {fleet: 8}\nsweep: {path: policy.horizon, values: [3, 2000000]}"), r"sweep point policy\.horizon=2000000: invalid spec .*policy \(from --set\): the mpc policy's QP"),
}


def _write(tmp_path: Path, name: str) -> Path:
    (old, new), _ = CASES[name]
    assert old in BASE, name
    p = tmp_path / f"{name}.yaml"
    p.write_text(BASE.replace(old, new, 1))
    return p


def test_the_base_spec_is_valid(tmp_path):
    p = tmp_path / "good.yaml"
    p.write_text(BASE)
    res = subprocess.run([sys.executable, "-m", "e2eqp_cli.cli", "validate", str(p)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr


def test_every_bad_input_class_exits_2_with_file_field_and_line(tmp_path):
    files = [_write(tmp_path, n) for n in CASES]
    res = subprocess.run([sys.executable, "-m", "e2eqp_cli.cli", "validate", *map(str, files)], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 2
    out = " ".join((res.stdout + res.stderr).split())
    assert "Traceback" not in out and "internal error" not in out, out
    assert " ok " not in f" {out} ", out
    # one paragraph per file, in order
    paras = re.split(r"error: (?=\S+\.yaml: )", out)[1:]
    assert len(paras) == len(CASES), out
    for name, para in zip(CASES, paras):
        assert para.startswith(str(tmp_path / f"{name}.yaml")), (name, para)
        assert re.search(CASES[name][1], para), (name, para)


def test_numbers_in_exponent_form_are_numbers_everywhere():
    ls = load_spec(None, ["train.lr=1e-3", "policy.cost.Q=[1e-3, 2E+1]", "disturbance.std=5e-2",
                          "plant.randomize.input_gain={uniform: [7e-1, 13e-1]}"], text=BASE)
    assert ls.spec.train.lr == 1e-3 and ls.spec.policy.cost.Q == [1e-3, 20.0] and ls.spec.disturbance.std == 0.05
    assert ls.spec.plant.randomize["input_gain"].args == (0.7, 1.3)


def _bomb(levels: int) -> str:
    lines = ['a: &a ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    prev = "a"
    for c in "bcdefghijk"[:levels]:
        lines.append(f"{c}: &{c} [" + ", ".join([f"*{prev}"] * 9) + "]")
        prev = c
    return "\n".join(lines) + f"\nname: bomb\nsweep: {{path: seed, values: *{prev}}}\n"


@pytest.mark.parametrize("levels", [7, 9])
def test_an_alias_bomb_is_refused_within_a_second(levels):
    t0 = time.perf_counter()
    with pytest.raises(SpecError, match="expands to more than 100000 nodes through aliases"):
        load_spec(None, [], text=_bomb(levels))
    assert time.perf_counter() - t0 < 1.0


def test_an_alias_bomb_exits_2_from_the_cli(tmp_path):
    p = tmp_path / "bomb.yaml"
    p.write_text(_bomb(9))
    res = subprocess.run([sys.executable, "-m", "e2eqp_cli.cli", "validate", str(p)], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert res.returncode == 2 and "alias bomb" in res.stderr, res.stderr


def test_the_readme_spec_and_every_sweep_point_build(tmp_path):
    """The README's example spec (its `sweep:` over objective.over_plants.beta included)."""
    from e2eqp_cli.assemble import check_buildable, check_sweep

    text = (ROOT / "README.md").read_text()
    block = re.search(r"## A spec, section by section\n\n```yaml\n(.*?)```", text, re.S).group(1)
    p = tmp_path / "readme.yaml"
    p.write_text(block)
    ls = load_spec(p)
    check_buildable(ls)
    assert check_sweep(ls) == [f"objective.over_plants.beta={v}" for v in (0.01, 0.1, 1, 10)]
    with pytest.raises(SpecError, match=r"sweep\.path .*no field `beta`"):
        load_spec(p, ["objective.over_plants=mean"])


def test_eval_fleet_option_is_memory_checked_before_allocating(tmp_path):
    """`eval --fleet 1e9` is refused with exit 2 and the estimate (not a crash while allocating)."""
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "e2eqp_cli", "eval", str(ROOT / "tests" / "assets" / "di_projection.yaml"),
                        "--untrained", "--fleet", "1000000000", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    assert re.search(r"--fleet 1000000000: .*needs about [\d.e+]+ GiB, more than this machine's", r.stderr), r.stderr
    assert time.perf_counter() - t0 < 30
