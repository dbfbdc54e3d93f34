"""`e2eqp validate` on good and bad specs: exit codes, messages (field path, line, allowed
values), and never a traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from e2eqp_cli.cli import app

ROOT = Path(__file__).resolve().parents[2]
BAD = ROOT / "tests" / "assets" / "bad"
runner = CliRunner()


def run(*args: str):
    return runner.invoke(app, list(args))


def test_every_repo_spec_is_valid():
    specs = sorted(str(p) for p in (ROOT / "specs").glob("*.yaml"))
    assert specs, "the repository ships specs"
    res = run("validate", *specs)
    assert res.exit_code == 0, res.output
    assert res.output.count("ok ") == len(specs)


@pytest.mark.parametrize(
    "name, pattern",
    [
        ("misspelled_key.yaml", r"train\.lrr \(line 7\): unknown field `lrr`; allowed: iterations.*Did you mean `lr`\?"),
        ("wrong_type.yaml", r"policy\.horizon \(line 5\): .*integer.*given: 'ten'"),
        ("unknown_plant.yaml", r"plant\.kind \(line 3\): unknown plant kind `duble_integrator`; known: .*double_integrator.*Did you mean `double_integrator`\?"),
        ("negative_horizon.yaml", r"objective\.horizon \(line 5\): Input should be greater than 0 \(given: -5\)"),
        ("lo_gt_hi.yaml", r"plant\.randomize\.input_gain \(line 5\): uniform: lo must be <= hi, got lo=1\.3 > hi=0\.7"),
        ("invalid_yaml.yaml", r"invalid YAML at line \d+, column \d+"),
        ("negative_dt.yaml", r"plant\.params\.dt \(line 4\): Input should be greater than 0 \(given: -0\.1\)"),
        ("unknown_structure.yaml", r"policy\.structure \(line 3\): unknown policy structure `mcp`; allowed: projection, mlp, mpc.*Did you mean `mpc`\?"),
        ("bad_state_name.yaml", r"initial_state\.states\.pos \(line 4\): `double_integrator` has no state `pos`; states: position, velocity\. Did you mean `position`\?"),
        ("unphysical_randomize.yaml", r"plant\.randomize\.damping \(line 5\): the distribution reaches -1, outside the physical range"),
    ],
)
def test_bad_spec_message_and_exit_code(name, pattern):
    res = run("validate", str(BAD / name))
    assert res.exit_code == 2
    msg = " ".join(res.output.split())  # rich may wrap lines
    assert str(BAD / name).split("/")[-1] in msg
    import re

    assert re.search(pattern, msg), msg
    assert "Traceback" not in res.output


def test_missing_file():
    res = run("validate", "no/such/spec.yaml")
    assert res.exit_code == 2
    assert "no/such/spec.yaml: no such file" in " ".join(res.output.split())


def test_set_override_is_validated_and_marked():
    spec = str(ROOT / "specs" / "di_h2.yaml")
    res = run("validate", spec, "--set", "train.iterations=-1")
    assert res.exit_code == 2
    assert "train.iterations (from --set): Input should be greater than or equal to 0" in " ".join(res.output.split())
    res = run("validate", spec, "--set", "train.iterations=7")
    assert res.exit_code == 0 and "7 iterations" in res.output
    res = run("validate", spec, "--set", "train.iterations")
    assert res.exit_code == 2 and "expected dotted.path=value" in res.output


def test_real_process_prints_no_traceback():
    """The installed console entry point, as a user runs it."""
    proc = subprocess.run(
        [sys.executable, "-m", "e2eqp_cli.cli", "validate", str(BAD / "unknown_plant.yaml")],
        capture_output=True, text=True, cwd=ROOT,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr + proc.stdout
    assert "unknown plant kind" in proc.stderr


def test_explain_lists_fields_and_plants():
    res = run("validate", "--explain")
    assert res.exit_code == 0
    for needle in ("objective.horizon", "over_plants", "double_integrator", "params.dt"):
        assert needle in res.output
