"""The "allowed: …" list of an unknown key inside a discriminated union names the fields of the
member the section selects (its `kind`, or the default kind when none is written), not those of
the union's first member."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from e2eqp_cli.blackbox_spec import AnalyticGradient, ESGradient, SPSAGradient
from e2eqp_cli.config import load_spec
from e2eqp_cli.errors import SpecError
from e2eqp_cli.risk import RISKS

ROOT = Path(__file__).resolve().parents[2]
BASE = (ROOT / "specs" / "pendulum_projection.yaml").read_text()


def _error(old: str, new: str) -> str:
    assert old in BASE
    with pytest.raises(SpecError) as exc:
        load_spec(text=BASE.replace(old, new, 1))
    return str(exc.value)


def _allowed(msg: str, key: str) -> list[str]:
    m = re.search(rf"unknown field `{key}`; allowed: ([^.]*)\.", msg)
    assert m, msg
    return m.group(1).split(", ")


@pytest.mark.parametrize("section, model, key", [
    ("{kind: spsa, pairs: 4, cc: 0.1}", SPSAGradient, "cc"),
    ("{kind: es, pairs: 4, sigmaa: 0.1}", ESGradient, "sigmaa"),
    ("{pairs: 4}", AnalyticGradient, "pairs"),  # kind defaulted to analytic
])
def test_gradient_typo_lists_its_members_fields(section, model, key):
    msg = _error("  curriculum:", f"  gradient: {section}\n  curriculum:")
    assert _allowed(msg, key) == list(model.model_fields), msg
    assert f"train.gradient.{key} (line " in msg, msg  # the member tag is not part of the path


@pytest.mark.parametrize("kind", ["cvar", "entropic"])
def test_risk_typo_lists_that_operators_fields(kind):
    model = RISKS[kind].spec
    field = next(f for f in model.model_fields if f != "kind")
    msg = _error("  over_plants: mean", f"  over_plants: {{kind: {kind}, {field}: 0.5, {field}x: 1}}")
    assert _allowed(msg, f"{field}x") == list(model.model_fields), msg
    assert f"Did you mean `{field}`?" in msg, msg
