"""A clone is the whole project: no absolute paths, README set-up and links, Makefile defaults,
the shipped specs as package data."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _tracked() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")  # pragma: no cover - a release tarball
    return [ROOT / p for p in out.splitlines()]


def test_no_tracked_file_names_a_path_outside_the_repository():
    bad = []
    pat = re.compile(r"(/work/|\.\./shared|/home/[a-z]|/Users/[A-Za-z])")
    for p in _tracked():
        if p.suffix in (".png", ".mat", ".pt", ".mcap") or not p.is_file():
            continue
        try:
            text = p.read_text()
        except UnicodeDecodeError:
            continue
        for i, line in enumerate(text.splitlines(), 1):
            if pat.search(line) and p.name != "test_clone.py":
                bad.append(f"{p.relative_to(ROOT)}:{i}: {line.strip()[:80]}")
    assert not bad, "\n".join(bad)


def test_readme_links_point_inside_the_repository():
    text = (ROOT / "README.md").read_text()
    links = re.findall(r"\]\(([^)#]+)\)", text)
    assert "docs/architecture.md" in links
    for link in links:
        assert not link.startswith(("/", "..")), link
        if not link.startswith("http"):
            # docs/architecture.md is written on another branch; every other link must resolve now
            assert (ROOT / link).exists() or link == "docs/architecture.md", link


def test_readme_first_block_creates_and_activates_the_venv_before_installing():
    text = (ROOT / "README.md").read_text()
    first = re.findall(r"```bash\n(.*?)```", text, re.S)[0].splitlines()
    venv = next(i for i, l in enumerate(first) if "-m venv" in l)
    act = next(i for i, l in enumerate(first) if "activate" in l)
    inst = next(i for i, l in enumerate(first) if "make install" in l or "pip install" in l)
    assert venv <= act < inst or (venv == act < inst)
    assert "download.pytorch.org/whl/cpu" in text  # how to get the CPU-only torch wheel elsewhere


def _make_n(*args: str) -> str:
    if shutil.which("make") is None:
        pytest.skip("make not installed")
    return subprocess.run(["make", "-n", "-C", str(ROOT), *args], capture_output=True, text=True, check=True).stdout


def test_makefile_defaults_to_python3_and_never_calls_a_bare_e2eqp(tmp_path):
    # in a copy without .venv, PY falls back to python3 (not `python`, absent on stock machines)
    for f in ("Makefile", "pyproject.toml"):
        shutil.copy(ROOT / f, tmp_path / f)
    out = subprocess.run(["make", "-n", "-C", str(tmp_path), "reproduce", "install", "test"],
                         capture_output=True, text=True, check=True).stdout
    lines = [l for l in out.splitlines() if not l.startswith("make")]
    assert all(l.split()[0] in ("python3", "@python3") or l.startswith("python3") for l in lines), lines
    assert not any(re.match(r"@?e2eqp\b", l) for l in lines)
    assert "-m e2eqp_cli reproduce" in out
    # install is what e2eqp needs; the test extras come with `dev` (and `test` when they are missing)
    inst = subprocess.run(["make", "-n", "-C", str(tmp_path), "install"], capture_output=True, text=True, check=True).stdout
    assert "pip install -e ." in inst and "[dev]" not in inst
    dev = subprocess.run(["make", "-n", "-C", str(tmp_path), "dev"], capture_output=True, text=True, check=True).stdout
    assert "'.[dev]'" in dev


def test_ci_installs_the_dev_extra_and_runs_the_readmes_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    assert "python3 -m venv" in ci and "make dev" in ci and "make test" in ci
    assert "make test" in (ROOT / "README.md").read_text()


def test_python_m_e2eqp_cli_is_the_cli():
    r = subprocess.run([sys.executable, "-m", "e2eqp_cli", "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    from e2eqp_cli import __version__

    assert r.stdout.strip().endswith(__version__)


def test_shipped_specs_are_found_from_an_installed_layout(tmp_path):
    """The wheel layout (setup.py maps specs/ to e2eqp_cli/specs/): no checkout around it, run
    from another directory, the reproduce context still finds every shipped spec."""
    site = tmp_path / "site"
    shutil.copytree(ROOT / "e2eqp_cli", site / "e2eqp_cli", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(ROOT / "specs", site / "e2eqp_cli" / "specs")
    code = ("import e2eqp_cli.reproduce as r, pathlib; print(r.SPECS_DIR);"
            "c = r.Context(out_dir=pathlib.Path('o'), quick=True, force=False);"
            "print(c.load('di_h2.yaml').spec.name)")
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(site), "HOME": str(tmp_path)}
    work = tmp_path / "elsewhere"
    work.mkdir()
    r = subprocess.run([sys.executable, "-c", code], cwd=work, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    specs_dir, name = r.stdout.split()
    assert Path(specs_dir) == site / "e2eqp_cli" / "specs" and name == "di_h2"


def test_setup_ships_every_spec_as_package_data():
    text = (ROOT / "setup.py").read_text()
    assert '"e2eqp_cli.specs": "specs"' in text and '"*.yaml"' in text


def test_readme_example_spec_and_every_sweep_point_build():
    import torch

    from e2eqp_cli.assemble import build_experiment
    from e2eqp_cli.config import load_spec
    from e2eqp_cli.sweep import sweep_points

    block = re.findall(r"```yaml\n(.*?)```", (ROOT / "README.md").read_text(), re.S)[0]
    ls = load_spec(text=block)
    pts = sweep_points(ls)
    assert len(pts) == len(ls.spec.sweep.values) >= 2
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        for _label, ov in pts:
            build_experiment(load_spec(text=block, overrides=ov))
    finally:
        torch.set_default_dtype(old)
