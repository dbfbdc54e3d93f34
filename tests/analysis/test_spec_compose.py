"""`extends:` spec composition: merge rules, errors, and lander_nominal as a few lines."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from e2eqp_cli.cli import app
from e2eqp_cli.config import load_spec, resolved_yaml
from e2eqp_cli.errors import SpecError
from e2eqp_cli.spec_compose import DELETE, Replace, merge

ROOT = Path(__file__).resolve().parents[2]
ASSETS = ROOT / "tests" / "assets"
runner = CliRunner()


def test_lander_nominal_is_lander_dr_without_randomization():
    short = load_spec(ASSETS / "lander_nominal_extends.yaml").spec
    full = load_spec(ROOT / "specs" / "lander_nominal.yaml").spec
    assert resolved_yaml(short) == resolved_yaml(full)
    assert len((ASSETS / "lander_nominal_extends.yaml").read_text().splitlines()) < 8


def test_mappings_merge_and_the_rest_replaces():
    s = load_spec(ASSETS / "di_mpc_tight.yaml").spec
    base = load_spec(ASSETS / "di_mpc.yaml").spec
    assert s.name == "di_mpc_tight" and s.policy.input_bounds.lo == [-0.5]
    assert s.policy.cost == base.policy.cost and s.policy.horizon == base.policy.horizon  # kept
    assert s.objective.loss.R == 0.1 and s.objective.loss.Q == base.objective.loss.Q  # merged
    assert s.train == base.train


def test_merge_rules():
    parent = {"a": {"x": 1, "y": [1, 2]}, "p": {"structure": "mpc", "horizon": 10}, "k": 3}
    assert merge(parent, {"a": {"y": [3]}}) == {"a": {"x": 1, "y": [3]}, "p": parent["p"], "k": 3}
    assert merge(parent, {"p": {"structure": "linear_gain", "K": "lqr"}})["p"] == {"structure": "linear_gain", "K": "lqr"}
    assert merge(parent, {"a": Replace({"z": 0})})["a"] == {"z": 0}
    assert "k" not in merge(parent, {"k": DELETE})
    assert merge(parent, {"a": None})["a"] is None


def test_overrides_apply_to_the_merged_spec():
    s = load_spec(ASSETS / "di_mpc_tight.yaml", ["policy.horizon=5"]).spec
    assert s.policy.horizon == 5 and s.policy.input_bounds.hi == [0.5]


def test_errors(tmp_path):
    (tmp_path / "a.yaml").write_text("extends: b.yaml\nname: a\n")
    (tmp_path / "b.yaml").write_text("extends: a.yaml\nname: b\n")
    with pytest.raises(SpecError, match=r"a cycle of specs \(a.yaml -> b.yaml -> a.yaml\)"):
        load_spec(tmp_path / "a.yaml")
    (tmp_path / "c.yaml").write_text("extends: missing.yaml\n")
    with pytest.raises(SpecError, match="field `extends`: no such spec file"):
        load_spec(tmp_path / "c.yaml")
    (tmp_path / "d.yaml").write_text("extends: 3\n")
    with pytest.raises(SpecError, match=r"field `extends` \(line 1\): expected a spec file path"):
        load_spec(tmp_path / "d.yaml")
    (tmp_path / "e.yaml").write_text("name: e\nplant: {kind: double_integrator, randomize: !replace {}}\n")
    with pytest.raises(SpecError, match="only mean something in a spec that `extends`"):
        load_spec(tmp_path / "e.yaml")
    (tmp_path / "f.yaml").write_text(f"extends: {ASSETS / 'di_mpc.yaml'}\npolicy: {{horizn: 3}}\n")
    with pytest.raises(SpecError, match="horizn"):
        load_spec(tmp_path / "f.yaml")


def test_validate_names_the_chain_and_show_prints_the_merged_spec():
    res = runner.invoke(app, ["validate", str(ASSETS / "lander_nominal_extends.yaml")])
    assert res.exit_code == 0, res.output
    assert "extends" in res.output and "lander_dr.yaml" in res.output
    res = runner.invoke(app, ["show", str(ASSETS / "di_mpc_tight.yaml")])
    assert res.exit_code == 0, res.output
    assert "di_mpc_tight" in res.output and "horizon: 10" in res.output


def test_a_run_of_an_extends_spec_is_self_contained(tmp_path):
    """spec.yaml of the run is the merged spec (it loads alone, equal to resolved.yaml's spec);
    eval, report and analyze work from the run directory alone after moving it, with the spec
    files gone."""
    import shutil

    from e2eqp_cli.config import load_spec, resolved_yaml

    src = tmp_path / "specs"
    src.mkdir()
    for f in ("di_mpc.yaml", "di_mpc_tight.yaml"):
        shutil.copy(ASSETS / f, src / f)
    res = runner.invoke(app, ["train", str(src / "di_mpc_tight.yaml"), "--out", str(tmp_path / "runs"), "-q",
                              "--set", "train.iterations=2"])
    assert res.exit_code == 0, res.output
    run = next((tmp_path / "runs" / "di_mpc_tight").iterdir())
    text = (run / "spec.yaml").read_text()
    assert not any(ln.startswith("extends") for ln in text.splitlines()) and "di_mpc_tight.yaml <- di_mpc.yaml" in text
    shutil.rmtree(src)  # neither the child nor its parent exists any more
    moved = tmp_path / "elsewhere" / "myrun"
    shutil.move(str(run), moved)
    alone = load_spec(moved / "spec.yaml", ["train.iterations=2"])
    assert resolved_yaml(alone.spec) == (moved / "resolved.yaml").read_text()
    for cmd in (["eval", str(moved), "--out", str(tmp_path / "o")], ["report", str(moved), "--out", str(tmp_path / "o")],
                ["analyze", str(moved), "--out", str(tmp_path / "o")]):
        r = runner.invoke(app, cmd)
        assert r.exit_code == 0, (cmd, r.output)
    assert list(moved.glob("eval-trained-*.json")) and (moved / "analysis.json").exists()
    assert list((moved / "figures").glob("*.png"))
