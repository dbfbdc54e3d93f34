"""Helpers of the CLI tests (imported by name: `conftest` is ambiguous across test folders)."""

from __future__ import annotations

from pathlib import Path

from typer.testing import CliRunner

ROOT = Path(__file__).resolve().parents[2]
ASSETS = ROOT / "tests" / "assets"
SPEC = ASSETS / "di_projection.yaml"
MPC = ASSETS / "di_mpc.yaml"


def invoke(*args, env=None):
    from e2eqp_cli.cli import app

    return CliRunner().invoke(app, [str(a) for a in args], env=env)
