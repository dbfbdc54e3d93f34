"""A run directory is self-contained: the files its spec references (a cvxpy policy's problem file,
a MuJoCo plant's model) are copied into it and its resolved.yaml names the copies relative to it, so
`e2eqp eval` and `e2eqp export` work on a run directory that was moved, with the originals deleted."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from e2eqp_cli.cli import app
from e2eqp_cli.config import load_spec
from e2eqp_cli.train import run_training

ROOT = Path(__file__).resolve().parents[2]


def _fixture_texts() -> tuple[str, str]:
    import importlib.util

    s = importlib.util.spec_from_file_location("export_conftest", Path(__file__).parent / "conftest.py")
    m = importlib.util.module_from_spec(s)
    s.loader.exec_module(m)
    return m.CVXPY_PROBLEM, m.CVXPY_SPEC


CVXPY_PROBLEM, CVXPY_SPEC = _fixture_texts()


def _eval_and_export(run: Path, tmp: Path, to: str) -> dict:
    r = CliRunner().invoke(app, ["eval", str(run), "--fleet", "4"])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["export", str(run), "--to", to, "--out", str(tmp / "exported"), "--check-obs", "40"])
    assert r.exit_code == 0, r.output
    return json.loads((tmp / "exported" / "check.json").read_text())


def test_moved_cvxpy_run_evaluates_and_exports(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "box_problem.py").write_text(CVXPY_PROBLEM)  # named by an absolute path in the spec
    (src / "spec.yaml").write_text(CVXPY_SPEC.format(problem=(src / "box_problem.py").as_posix()))
    run = run_training(load_spec(src / "spec.yaml", ["train.iterations=1"]), tmp_path / "runs").run_dir
    problem = yaml.safe_load((run / "resolved.yaml").read_text())["policy"]["problem"]
    assert not Path(problem.split(":")[0]).is_absolute() and (run / problem.split(":")[0]).is_file(), problem
    moved = tmp_path / "elsewhere" / "the_run"
    moved.parent.mkdir()
    shutil.move(str(run), moved)
    shutil.rmtree(src)
    rep = _eval_and_export(moved, tmp_path, "json")
    assert rep["numpy_vs_torch"]["max_rel_du"] <= 1e-10


def test_moved_mujoco_run_evaluates_and_exports(tmp_path):
    pytest.importorskip("mujoco", reason="mujoco is a runtime dependency of the MuJoCo plant")
    src = tmp_path / "src"
    (src / "models").mkdir(parents=True)
    shutil.copy(ROOT / "specs" / "models" / "cartpole.xml", src / "models" / "cartpole.xml")
    shutil.copy(ROOT / "specs" / "mujoco_cartpole.yaml", src / "spec.yaml")
    over = ["train.iterations=1", "train.plants=2", "train.gradient.pairs=1", "objective.horizon=5", "policy.horizon=5",
            "eval.horizon=5", "eval.fleet=4", "log.rollouts=0"]
    run = run_training(load_spec(src / "spec.yaml", over), tmp_path / "runs").run_dir
    model = yaml.safe_load((run / "resolved.yaml").read_text())["plant"]["params"]["model"]
    assert model == "models/cartpole.xml" and (run / model).is_file(), model
    moved = tmp_path / "elsewhere" / "the_run"
    moved.parent.mkdir()
    shutil.move(str(run), moved)
    shutil.rmtree(src)
    rep = _eval_and_export(moved, tmp_path, "json")
    assert rep["numpy_vs_torch"]["max_rel_du"] <= 1e-10
    # a resume of the moved run finds its own copies (the checkpoint's spec names them too)
    from e2eqp_cli.runs import release_locks

    release_locks()  # this process trained the run (and holds its lock); resume it as a new writer would
    r = CliRunner().invoke(app, ["train", "--resume", str(moved), "--set", "train.iterations=2", "-q"])
    assert r.exit_code == 0, r.output
