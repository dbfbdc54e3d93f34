"""Shared fixtures of the CLI tests: tiny specs and one trained run reused read-only."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

ROOT = Path(__file__).resolve().parents[2]
ASSETS = ROOT / "tests" / "assets"
SPEC = ASSETS / "di_projection.yaml"
MPC = ASSETS / "di_mpc.yaml"


def invoke(*args, env=None):
    from e2eqp_cli.cli import app

    return CliRunner().invoke(app, [str(a) for a in args], env=env)


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory) -> Path:
    """A 4-iteration run of di_projection (copy it before writing into it)."""
    out = tmp_path_factory.mktemp("runs")
    res = invoke("train", SPEC, "--out", out, "-q", "--set", "train.iterations=4")
    assert res.exit_code == 0, res.output
    return next((out / "di_projection").iterdir())


@pytest.fixture
def run_copy(trained_run, tmp_path) -> Path:
    dst = tmp_path / "runs" / "di_projection" / trained_run.name
    shutil.copytree(trained_run, dst)
    return dst
