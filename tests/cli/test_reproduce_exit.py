"""`e2eqp reproduce`: a crashing experiment makes the command fail; --quick marks the claims it
cannot judge "n/a (quick)"."""

from __future__ import annotations

import json
import sys
import types

import pytest
from cli_helpers import invoke

import e2eqp_cli.reproduce as R


def _experiment(monkeypatch, name, fn):
    mod = types.ModuleType(f"e2eqp_cli.experiments.{name}")
    mod.TITLE = name
    mod.reproduce = fn
    monkeypatch.setitem(sys.modules, mod.__name__, mod)
    monkeypatch.setattr(R, "EXPERIMENTS", [*R.EXPERIMENTS, name])


def _ok(ctx):
    return {"figures": [], "notes": "", "claims": [
        {"claim": "structural", "paper": "≡", "measured": "Δ = 0", "holds": True, "judged_in_quick": True},
        {"claim": "undecided at this budget", "paper": "x", "measured": "y", "holds": None},
        {"claim": "paper-scale number", "paper": "< 1/3", "measured": "0.9", "holds": False},
    ]}


def _boom(ctx):
    raise ZeroDivisionError("a bug in the experiment")


@pytest.mark.parametrize("quick", [True, False])
def test_a_crashing_experiment_exits_non_zero(tmp_path, monkeypatch, quick):
    _experiment(monkeypatch, "fake_ok", _ok)
    _experiment(monkeypatch, "fake_boom", _boom)
    res = invoke("reproduce", "--only", "fake_ok", "--only", "fake_boom", "--out", tmp_path, *(["--quick"] if quick else []))
    assert res.exit_code == 1, res.output
    assert "1 experiment crashed: fake_boom" in res.output and "Traceback" not in res.output
    report = (tmp_path / "REPORT.md").read_text()  # the report is still written, with the crash in it
    assert "fake_boom ran to completion" in report and "ZeroDivisionError" in report


def test_a_run_without_crashes_exits_0_and_quick_marks_what_it_cannot_judge(tmp_path, monkeypatch):
    _experiment(monkeypatch, "fake_ok", _ok)
    res = invoke("reproduce", "--only", "fake_ok", "--out", tmp_path, "--quick")
    assert res.exit_code == 0, res.output
    rows = [l for l in (tmp_path / "REPORT.md").read_text().splitlines() if l.startswith("| fake_ok")]
    assert rows[0].endswith("| yes |")
    assert rows[1].endswith("| n/a (quick) |") and rows[2].endswith("| n/a (quick) |")
    claims = json.loads((tmp_path / "claims.json").read_text())
    assert [c["holds"] for c in claims] == [True, None, None]
    # the full budget judges them
    res = invoke("reproduce", "--only", "fake_ok", "--out", tmp_path / "full")
    rows = [l for l in (tmp_path / "full" / "REPORT.md").read_text().splitlines() if l.startswith("| fake_ok")]
    assert rows[2].endswith("| **no** |")
