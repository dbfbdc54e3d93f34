"""The architecture rules of docs/architecture.md, checked statically (tests/arch_scan.py).

Each test fails when its rule is broken (each was checked red by breaking it once: a second
`class Strict`, a `monkeypatch.setattr(module, "FLAG", True)` in a test, a 4-tuple returned by a
function another module calls, a 401-line module)."""

from __future__ import annotations

import ast
import textwrap

import arch_scan as scan
import pytest

#: modules over 400 lines that stay, and why (docs/architecture.md, "Large modules and functions")
ALLOWED_MODULES: dict[str, str] = {}

#: functions over 80 lines that stay: one piece of math, or open with their owner
ALLOWED_FUNCTIONS = {
    "e2eqp_cli/qp/_ipm.py:ipm": "one interior-point iteration loop",
    "e2eqp_cli/qp/_bounds.py:bound_pdas": "one primal–dual active-set iteration",
    "e2eqp_cli/qp/_dual_kernel.py:_member": "one numba kernel: the Goldfarb–Idnani iteration of one member",
    "e2eqp_cli/qp/compile.py:compile_qp": "81 lines, at the ~80 limit: the DPP/QP checks, the probe of cvxpy's canonical data at the unit parameter vectors, and the assembly",
    "e2eqp_cli/qp/layer.py:solve_qp": "the public entry point: 60 of its 87 lines are the docstring (the solver contract)",
}

#: module-level names of the package that tests may set, and why
ALLOWED_SWITCHES = {
    # a registry, extended by a test with a fake experiment (as tests register structures)
    "e2eqp_cli.reproduce.EXPERIMENTS",
}


def test_no_module_or_function_over_the_size_limits():
    mods, funcs = scan.oversized()
    assert set(mods) <= set(ALLOWED_MODULES), {k: mods[k] for k in set(mods) - set(ALLOWED_MODULES)}
    assert set(funcs) <= set(ALLOWED_FUNCTIONS), {k: funcs[k] for k in set(funcs) - set(ALLOWED_FUNCTIONS)}


def test_no_class_name_is_defined_twice_in_the_package():
    # Strict: green once the QP package holds the one QPData (qp's #16 item 4 removes the copy in
    # policies/base.py); until that merge it lists QPData.
    assert scan.duplicate_classes() == {}


def test_no_module_level_switch_is_set_by_tests_or_benchmarks():
    hits = [h for h in scan.switch_patches() if h.split()[-1] not in ALLOWED_SWITCHES]
    assert hits == []


def test_no_positional_tuple_of_more_than_three_results_crosses_a_module_boundary():
    # Strict outside qp/ (qp's NamedTuples are its item 4): QPData.as_args in policies/base.py goes
    # with QPData's move into the QP package.
    assert scan.wide_tuple_returns() == {}


def test_runs_are_loaded_through_one_home():
    """torch.load only in runs.load_checkpoint (weights_only=True); experiments and reports load a
    trained run with assemble.load_trained, never a checkpoint themselves."""
    calls = scan.checkpoint_loads()
    assert calls["torch.load"] == ["e2eqp_cli/runs.py"]
    mine = [m for m in calls["load_checkpoint"]
            if m.startswith(("e2eqp_cli/experiments/", "e2eqp_cli/report", "e2eqp_cli/reproduce"))]
    assert set(mine) <= {"e2eqp_cli/experiments/lander.py"}  # open this round: owner lander (docs/architecture.md)


#: modules where an import cycle was found (rollout -> objective -> plants -> gym_env -> rollout;
#: blackbox_spec -> config -> schema -> blackbox_spec), each imported first in a fresh process
CYCLE_PRONE = ["e2eqp_cli.rollout", "e2eqp_cli.objective", "e2eqp_cli.plants.gym_env", "e2eqp_cli.blackbox_spec",
               "e2eqp_cli.config.types", "e2eqp_cli.config", "e2eqp_cli.assemble", "e2eqp_cli.policies.mpc"]


def _import_alone(names: list[str]) -> dict:
    import json
    import subprocess
    import sys

    out = subprocess.run([sys.executable, str(scan.ROOT / "tests" / "arch_scan.py"), "--imports", *names],
                         capture_output=True, text=True, cwd=scan.ROOT, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_cycle_prone_modules_import_first_in_a_fresh_process():
    assert _import_alone(CYCLE_PRONE) == {}


@pytest.mark.slow
def test_every_module_imports_first_in_a_fresh_process():
    assert _import_alone([]) == {}


# ----------------------------------------------------------------- the scanners find what they look for
def test_switch_scanner_sees_each_form(tmp_path, monkeypatch):
    (tmp_path / "tests").mkdir()
    (tmp_path / "tests" / "test_x.py").write_text(textwrap.dedent('''
        import e2eqp_cli.reproduce as R
        from e2eqp_cli import runs
        def test_a(monkeypatch):
            monkeypatch.setattr(R, "EXPERIMENTS", [])
            monkeypatch.setattr("e2eqp_cli.runs.SOME_FLAG", True)
            monkeypatch.setattr(runs, "atomic_torch_save", print)   # a function: a test double, allowed
            runs.OTHER_FLAG = 3
    '''))
    monkeypatch.setattr(scan, "ROOT", tmp_path)
    hits = sorted(h.split()[-1] for h in scan.switch_patches(dirs=("tests",)))
    assert hits == ["e2eqp_cli.reproduce.EXPERIMENTS", "e2eqp_cli.runs.OTHER_FLAG", "e2eqp_cli.runs.SOME_FLAG"]


def test_tuple_and_class_scanners_see_a_violation(tmp_path, monkeypatch):
    pkg = tmp_path / "e2eqp_cli"
    pkg.mkdir()
    (pkg / "a.py").write_text("class Twice:\n    pass\n\ndef four():\n    return 1, 2, 3, 4\n\ndef three():\n    return 1, 2, 3\n")
    (pkg / "b.py").write_text("from e2eqp_cli.a import four, three\n\nclass Twice:\n    pass\n")
    for d in ("tests", "bench"):
        (tmp_path / d).mkdir()
    monkeypatch.setattr(scan, "ROOT", tmp_path)
    monkeypatch.setattr(scan, "PACKAGE", pkg)
    assert scan.wide_tuple_returns() == {"e2eqp_cli/a.py:four": 4}
    assert set(scan.duplicate_classes()) == {"Twice"}
    (pkg / "c.py").write_text("x = 1\n" * 401 + "def f():\n" + "    y = 1\n" * 81)
    mods, funcs = scan.oversized()
    assert mods == {"e2eqp_cli/c.py": 402 + 81} and funcs == {"e2eqp_cli/c.py:f": 82}
    ast.parse((pkg / "c.py").read_text())
