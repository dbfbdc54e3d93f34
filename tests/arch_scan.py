"""Static checks of the package's architecture rules (docs/architecture.md), by AST.

Run `python tests/arch_scan.py` for the report; `tests/test_architecture.py` asserts the rules.

- sizes: modules over MAX_MODULE lines, functions over MAX_FUNCTION lines;
- duplicate class names in the package;
- module-level switches of the package set by tests or benchmarks (monkeypatch.setattr,
  setattr, or an assignment `module.NAME = …` on an e2eqp_cli module);
- functions returning a positional tuple of more than three results that are used from another
  module.
"""

from __future__ import annotations

import ast
import collections
import importlib
import re
import sys
import types
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "e2eqp_cli"
MAX_MODULE, MAX_FUNCTION, MAX_TUPLE = 400, 80, 3
_CONSTANT = re.compile(r"^_*[A-Z][A-Z0-9_]*$")  # an ALL_CAPS module-level name: a setting, a switch


def _modules(root: Path | None = None):
    for p in sorted((PACKAGE if root is None else root).rglob("*.py")):
        yield p, ast.parse(p.read_text(encoding="utf-8"), filename=str(p))


def _rel(p: Path) -> str:
    return p.relative_to(ROOT).as_posix()


def oversized() -> tuple[dict[str, int], dict[str, int]]:
    """({module: lines} over MAX_MODULE, {"module:function": lines} over MAX_FUNCTION)."""
    mods, funcs = {}, {}
    for p, tree in _modules():
        n = len(p.read_text(encoding="utf-8").splitlines())
        if n > MAX_MODULE:
            mods[_rel(p)] = n
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = node.end_lineno - node.lineno + 1
                if length > MAX_FUNCTION:
                    funcs[f"{_rel(p)}:{node.name}"] = length
    return mods, funcs


def duplicate_classes() -> dict[str, list[str]]:
    """Class name -> the places it is defined, for names defined more than once in the package."""
    seen = collections.defaultdict(list)
    for p, tree in _modules():
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef):
                seen[node.name].append(f"{_rel(p)}:{node.lineno}")
    return {k: v for k, v in seen.items() if len(v) > 1}


def _package_module(dotted: str) -> types.ModuleType | None:
    if not dotted.startswith("e2eqp_cli"):
        return None
    try:
        return importlib.import_module(dotted)
    except ImportError:
        return None


def _module_aliases(tree: ast.Module) -> dict[str, types.ModuleType]:
    """Names a test file binds to e2eqp_cli modules (import x.y as z, from x import module)."""
    out = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                m = _package_module(a.name)
                if m is not None:
                    out[a.asname or a.name.split(".")[0]] = m if a.asname else importlib.import_module("e2eqp_cli")
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                m = _package_module(f"{node.module}.{a.name}")
                if m is not None:
                    out[a.asname or a.name] = m
    return out


def _resolve(expr: ast.expr, aliases: dict) -> types.ModuleType | None:
    """The e2eqp_cli module an expression names (`R`, `layer._dual`), or None."""
    if isinstance(expr, ast.Name):
        return aliases.get(expr.id)
    if isinstance(expr, ast.Attribute):
        base = _resolve(expr.value, aliases)
        obj = getattr(base, expr.attr, None) if base is not None else None
        return obj if isinstance(obj, types.ModuleType) and obj.__name__.startswith("e2eqp_cli") else None
    return None


def _is_switch(name: str, value: ast.expr | None) -> bool:
    return bool(_CONSTANT.match(name)) or isinstance(value, ast.Constant)


def switch_patches(dirs=("tests", "bench")) -> list[str]:
    """'file:line module.NAME' for every module-level name of the package a test or benchmark
    overrides: setattr / monkeypatch.setattr on an e2eqp_cli module (or its dotted string), or an
    assignment module.NAME = …, where NAME is ALL_CAPS or the new value is a literal."""
    hits = []
    for d in dirs:
        for p, tree in _modules(ROOT / d):
            aliases = _module_aliases(tree)
            for node in ast.walk(tree):
                if isinstance(node, ast.Call) and isinstance(node.func, (ast.Attribute, ast.Name)):
                    fname = node.func.attr if isinstance(node.func, ast.Attribute) else node.func.id
                    if fname != "setattr" or not node.args:
                        continue
                    a = node.args
                    if isinstance(a[0], ast.Constant) and isinstance(a[0].value, str) and "." in a[0].value:
                        mod, _, name = a[0].value.rpartition(".")  # monkeypatch.setattr("pkg.mod.NAME", v)
                        if _package_module(mod) is not None and _is_switch(name, a[1] if len(a) > 1 else None):
                            hits.append(f"{_rel(p)}:{node.lineno} {mod}.{name}")
                    elif len(a) >= 2 and isinstance(a[1], ast.Constant) and isinstance(a[1].value, str):
                        m = _resolve(a[0], aliases)
                        if m is not None and _is_switch(a[1].value, a[2] if len(a) > 2 else None):
                            hits.append(f"{_rel(p)}:{node.lineno} {m.__name__}.{a[1].value}")
                elif isinstance(node, (ast.Assign, ast.AugAssign)):
                    targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                    for t in targets:
                        if isinstance(t, ast.Attribute):
                            m = _resolve(t.value, aliases)
                            if m is not None and _is_switch(t.attr, node.value):
                                hits.append(f"{_rel(p)}:{node.lineno} {m.__name__}.{t.attr}")
    return hits


def wide_tuple_returns(skip=("e2eqp_cli/qp/",)) -> dict[str, int]:
    """"module:function" -> tuple width, for functions (outside `skip`) that return a positional
    tuple of more than MAX_TUPLE elements and whose name another module of the package, the
    tests or the benchmarks uses."""
    sources = {_rel(p): p.read_text(encoding="utf-8") for d in ("e2eqp_cli", "tests", "bench")
               for p in sorted((ROOT / d).rglob("*.py"))}
    out = {}
    for p, tree in _modules():
        rel = _rel(p)
        if any(rel.startswith(s) for s in skip):
            continue
        for node in ast.walk(tree):
            if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) or node.name.startswith("__"):
                continue
            width = max((len(r.value.elts) for r in ast.walk(node)
                         if isinstance(r, ast.Return) and isinstance(r.value, ast.Tuple)), default=0)
            if width <= MAX_TUPLE:
                continue
            pat = re.compile(rf"\b{re.escape(node.name)}\b")
            if any(pat.search(src) for f, src in sources.items() if f != rel):
                out[f"{rel}:{node.name}"] = width
    return out


def modules_that_fail_to_import_alone(names: list[str] | None = None) -> dict[str, str]:
    """Module -> error, for package modules that cannot be imported first in a fresh process
    (an import cycle shows up only then). The third-party libraries are imported once, and each
    module is imported in a forked child, so the check takes seconds."""
    import os
    import pickle
    import tempfile

    import numpy  # noqa: F401  (shared by the children)
    import pydantic  # noqa: F401
    import scipy.linalg  # noqa: F401
    import torch  # noqa: F401

    if names is None:
        names = []
        for p in sorted(PACKAGE.rglob("*.py")):
            parts = list(p.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__main__":
                continue
            if parts[-1] == "__init__":
                parts = parts[:-1]
            names.append(".".join(parts))
    loaded = [m for m in sys.modules if m == "e2eqp_cli" or m.startswith("e2eqp_cli.")]
    if loaded:
        raise RuntimeError(f"run before importing e2eqp_cli (already imported: {loaded[:3]})")
    bad = {}
    for name in names:
        with tempfile.TemporaryFile() as f:
            pid = os.fork()
            if pid == 0:  # the child: import one module, report, exit without cleanup
                code = 0
                try:
                    importlib.import_module(name)
                except BaseException as exc:  # noqa: BLE001 - reported to the parent
                    f.write(pickle.dumps(f"{type(exc).__name__}: {exc}"))
                    f.flush()
                    code = 1
                os._exit(code)
            _, status = os.waitpid(pid, 0)
            if status:
                f.seek(0)
                data = f.read()
                bad[name] = pickle.loads(data) if data else f"exit status {status}"
    return bad


def checkpoint_loads() -> dict[str, list[str]]:
    """"torch.load" / "load_checkpoint" -> the modules that call it (calls, by AST)."""
    out: dict[str, list[str]] = {"torch.load": [], "load_checkpoint": []}
    for p, tree in _modules():
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            f = node.func
            if isinstance(f, ast.Attribute) and f.attr == "load" and isinstance(f.value, ast.Name) and f.value.id == "torch":
                out["torch.load"].append(_rel(p))
            elif (isinstance(f, ast.Name) and f.id == "load_checkpoint") or (
                    isinstance(f, ast.Attribute) and f.attr == "load_checkpoint"):
                out["load_checkpoint"].append(_rel(p))
    return {k: sorted(set(v)) for k, v in out.items()}


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    if sys.argv[1:2] == ["--imports"]:  # module -> error of each module that fails to import alone (JSON)
        import json

        print(json.dumps(modules_that_fail_to_import_alone(sys.argv[2:] or None)))
        raise SystemExit(0)
    mods, funcs = oversized()
    print(f"modules over {MAX_MODULE} lines:")
    for k, v in sorted(mods.items()):
        print(f"  {v:5d}  {k}")
    print(f"functions over {MAX_FUNCTION} lines:")
    for k, v in sorted(funcs.items()):
        print(f"  {v:5d}  {k}")
    print("class names defined more than once:")
    for k, v in sorted(duplicate_classes().items()):
        print(f"  {k}: {', '.join(v)}")
    print("module-level switches set by tests/benchmarks:")
    for h in switch_patches():
        print(f"  {h}")
    print(f"positional tuples of more than {MAX_TUPLE} results crossing a module boundary:")
    for k, v in sorted(wide_tuple_returns().items()):
        print(f"  {v}  {k}")
