"""Shared fixtures of the CLI tests: one trained run reused read-only (copy it to write)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from cli_helpers import SPEC, invoke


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
