"""qp/_numba_cache: a cached kernel that calls a compiled function of another module recompiles
when only that other module changed (numba's own cache looks at the caller's file alone)."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

from e2eqp_cli.qp import _numba_cache

MODULE = Path(_numba_cache.__file__)

# a fresh interpreter: load _numba_cache from its file (no torch import), refresh the toy
# package, then call its cached kernel
RUN = textwrap.dedent("""
    import importlib.util, sys
    from pathlib import Path
    root = Path(sys.argv[1])
    spec = importlib.util.spec_from_file_location("nc", sys.argv[2])
    nc = importlib.util.module_from_spec(spec); spec.loader.exec_module(nc)
    nc.refresh(root / "toy")
    sys.path.insert(0, str(root))
    from toy.a import f
    print(f())
""")


def _write(root: Path, g_value: int):
    pkg = root / "toy"
    pkg.mkdir(exist_ok=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "b.py").write_text(f"import numba\n\n\n@numba.njit(cache=True)\ndef g():\n    return {g_value}\n")
    (pkg / "a.py").write_text("import numba\n\nfrom toy.b import g\n\n\n@numba.njit(cache=True)\n"
                              "def f():\n    return g() + 1\n")


def _call(root: Path) -> int:
    out = subprocess.run([sys.executable, "-c", RUN, str(root), str(MODULE)], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    return int(out.stdout.strip().splitlines()[-1])


def test_a_change_of_a_callee_module_recompiles_the_caller(tmp_path):
    _write(tmp_path, 1)
    assert _call(tmp_path) == 2
    assert list((tmp_path / "toy" / "__pycache__").glob("a.f-*.nbc"))  # f's machine code is cached
    _write(tmp_path, 10)  # only b.py changes (same size: numba's stamp of a.py is unchanged)
    assert _call(tmp_path) == 11


def test_a_change_of_a_helper_compiled_through_an_alias_recompiles_the_caller(tmp_path):
    # as `_kernel.member`: c.py's helper is compiled by a decorator of d.py, so c.py never names
    # njit (the refresh used to hash only the files that do: an edit of `_dual_scan` was not seen)
    _write(tmp_path, 1)
    pkg = tmp_path / "toy"
    (pkg / "d.py").write_text("import numba\n\nmember = numba.njit(cache=True, inline='always')\n")
    (pkg / "c.py").write_text("from toy.d import member\n\n\n@member\ndef g():\n    return 3\n")
    (pkg / "a.py").write_text("import numba\n\nfrom toy.c import g\n\n\n@numba.njit(cache=True)\n"
                              "def f():\n    return g() + 1\n")
    assert _call(tmp_path) == 4
    assert b"njit" not in (pkg / "c.py").read_bytes()
    (pkg / "c.py").write_text("from toy.d import member\n\n\n@member\ndef g():\n    return 7\n")
    assert _call(tmp_path) == 8


def test_unchanged_sources_keep_the_cache(tmp_path):
    _write(tmp_path, 1)
    assert _call(tmp_path) == 2
    cache = tmp_path / "toy" / "__pycache__"
    before = sorted(p.name for p in cache.glob("*.nb*"))
    assert not _numba_cache.refresh(tmp_path / "toy")
    assert sorted(p.name for p in cache.glob("*.nb*")) == before and before


def test_the_qp_package_stamps_its_kernel_sources_on_import():
    folder = MODULE.parent
    stamp = folder / "__pycache__" / _numba_cache.STAMP
    assert stamp.read_text().strip() == _numba_cache.sources_hash(folder)
