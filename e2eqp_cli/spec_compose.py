"""Spec composition: ``extends:`` another spec and write only the keys that differ.

    extends: lander_dr.yaml            # or a list: [base.yaml, tweaks.yaml] (merged in order)
    name: lander_nominal
    plant:
      randomize: !replace {}           # take this value whole instead of merging into it

Merge rules (child over parent, applied recursively):

1. The parent path is relative to the folder of the spec that names it; a parent may itself
   extend another (a cycle is an error). A list of parents is merged left to right, then the child.
2. Two mappings merge key by key: a key only in the parent is kept, a key in the child wins.
3. Anything else (a list, a number, a string, null) in the child replaces the parent's value
   whole: lists are never concatenated.
4. A mapping whose discriminator (``kind`` or ``structure``) differs from the parent's replaces
   the parent's mapping whole (a `linear_gain` policy does not inherit an `mpc` policy's keys).
5. ``!replace VALUE`` takes VALUE whole, without merging; ``!delete`` (as the value) removes the
   key, so the schema's default applies instead of the parent's value.
6. ``--set`` overrides apply to the merged spec; ``e2eqp show`` prints the merged, resolved spec
   and ``e2eqp validate`` names the chain of files.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from e2eqp_cli.config.loader import SpecLoader, safe_load
from e2eqp_cli.errors import SpecError

DISCRIMINATORS = ("kind", "structure")


class Replace:
    def __init__(self, value):
        self.value = value


class _Delete:
    def __repr__(self) -> str:
        return "!delete"


DELETE = _Delete()


class _Loader(SpecLoader):
    """The spec loader (floats, duplicate keys, alias bombs) with the two marker tags."""


def _replace(loader, node):
    if isinstance(node, yaml.MappingNode):
        return Replace(loader.construct_mapping(node, deep=True))
    if isinstance(node, yaml.SequenceNode):
        return Replace(loader.construct_sequence(node, deep=True))
    return Replace(loader.construct_scalar(node))


_Loader.add_constructor("!replace", _replace)
_Loader.add_constructor("!delete", lambda loader, node: DELETE)


def _has_markers(x) -> bool:
    if isinstance(x, (Replace, _Delete)):
        return True
    if isinstance(x, dict):
        return any(_has_markers(v) for v in x.values())
    if isinstance(x, list):
        return any(_has_markers(v) for v in x)
    return False


def _strip(x):
    """Markers resolved against nothing (a key the parent does not have)."""
    if isinstance(x, Replace):
        return _strip(x.value)
    if isinstance(x, dict):
        return {k: _strip(v) for k, v in x.items() if v is not DELETE}
    if isinstance(x, list):
        return [_strip(v) for v in x]
    return x


def merge(parent: Any, child: Any) -> Any:
    """The child merged over the parent (rules 2–5 of the module docstring)."""
    if isinstance(child, Replace):
        return _strip(child.value)
    if not (isinstance(parent, dict) and isinstance(child, dict)):
        return _strip(child)
    if any(k in child and k in parent and child[k] != parent[k] for k in DISCRIMINATORS):
        return _strip(child)
    out = dict(parent)
    for k, v in child.items():
        if v is DELETE:
            out.pop(k, None)
        elif k in out:
            out[k] = merge(out[k], v)
        else:
            out[k] = _strip(v)
    return out


def _parse(text: str, source: str):
    try:
        return safe_load(text, source, loader_cls=_Loader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise SpecError(f"{source}: invalid YAML{where}: {getattr(exc, 'problem', None) or exc}") from None


def _parents(raw: dict, source: str) -> list[str]:
    ext = raw.get("extends")
    if isinstance(ext, str):
        return [ext]
    if isinstance(ext, list) and ext and all(isinstance(e, str) for e in ext):
        return list(ext)
    where = ""
    try:  # the line of the `extends:` key, as every other field error names its line
        text = Path(source).read_text()
        for i, ln in enumerate(text.splitlines(), 1):
            if ln.startswith("extends:"):
                where = f" (line {i})"
                break
    except (OSError, UnicodeDecodeError):
        pass
    raise SpecError(f"{source}: field `extends`{where}: expected a spec file path or a list of them, got {ext!r}")


def _load_chain(path: Path, seen: tuple[Path, ...], chain: list[Path]) -> dict:
    path = path.resolve()
    if path in seen:
        cycle = " -> ".join(p.name for p in (*seen, path))
        raise SpecError(f"{seen[-1]}: field `extends`: a cycle of specs ({cycle})")
    if not path.is_file():
        raise SpecError(f"{seen[-1] if seen else path}: field `extends`: no such spec file {path}")
    raw = _parse(path.read_text(), str(path))
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise SpecError(f"{path}: a spec must be a YAML mapping of sections, got a {type(raw).__name__}")
    chain.append(path)
    return _compose(raw, path, (*seen, path), chain)


def _compose(raw: dict, path: Path | None, seen: tuple[Path, ...], chain: list[Path]) -> dict:
    source = str(path) if path is not None else "<spec>"
    if "extends" not in raw:
        if _has_markers(raw) and not seen[:-1]:
            raise SpecError(f"{source}: `!replace` and `!delete` only mean something in a spec that `extends` another")
        return _strip(raw)
    base_dir = path.parent if path is not None else Path.cwd()
    merged: Any = {}
    for rel in _parents(raw, source):
        merged = merge(merged, _load_chain(base_dir / rel, seen if seen else (Path(source),), chain))
    child = {k: v for k, v in raw.items() if k != "extends"}
    return merge(merged, child)


def load_composed(text: str, path: str | Path | None, source: str) -> Any:
    """The spec document at `path` (text given) with every `extends` resolved, as plain YAML data.
    Without `extends` this is `yaml.safe_load` plus a clear error for a stray marker tag."""
    raw = _parse(text, source)
    if not isinstance(raw, dict):
        return raw
    p = Path(path).resolve() if path is not None else None
    return _compose(raw, p, (p,) if p is not None else (), [])


def extends_chain(path: str | Path) -> list[Path]:
    """The files a spec extends, nearest first (empty when it extends none)."""
    p = Path(path).resolve()
    raw = _parse(p.read_text(), str(p))
    chain: list[Path] = []
    if isinstance(raw, dict) and "extends" in raw:
        _compose(raw, p, (p,), chain)
    return chain


def self_contained_text(text: str, path: str | Path | None, source: str | None = None) -> str:
    """The spec text with every `extends` resolved into one YAML document (before any `--set`),
    headed by a comment naming the chain; a spec that extends nothing is returned unchanged. This
    is what a run directory keeps as spec.yaml and what a Ray worker gets instead of a file path,
    so that neither needs the parent files."""
    raw = _parse(text, source or str(path or "<spec>"))
    if not (isinstance(raw, dict) and "extends" in raw):
        return text
    p = Path(path).resolve() if path is not None else None
    chain: list[Path] = []
    merged = _compose(raw, p, (p,) if p is not None else (), chain)
    names = " <- ".join([p.name if p is not None else "<spec>"] + [c.name for c in chain])
    head = (f"# composed: {names} (`extends` resolved by e2eqp; the merged spec before --set, loadable on its own)\n")
    return head + yaml.safe_dump(merged, sort_keys=False, default_flow_style=None, width=100)
