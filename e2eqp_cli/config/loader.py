"""Loading a spec: YAML with line numbers, `--set` overrides, validation, friendly errors."""

from __future__ import annotations

import copy
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from e2eqp_cli.config import schema
from e2eqp_cli.config.types import PathError
from e2eqp_cli.config.unions import loc_tag, member_tags, model_of
from e2eqp_cli.errors import SpecError

#: a YAML document that expands (through aliases) to more nodes than this is refused: a spec is
#: a few hundred nodes, and the "billion laughs" alias bomb is 10⁹ from 1 KB.
MAX_NODES = 100_000

_FLOAT = re.compile(r"^[-+]?(\d[\d_]*)?\.?\d*[eE][-+]?\d+$")


class SpecLoader(yaml.SafeLoader):
    """Safe YAML with three fixes for specs: `1e-3` is a float (YAML 1.1 needs a dot: `1.0e-3`),
    a key given twice in one mapping is an error (not the last one silently winning), and a
    document that expands through aliases past MAX_NODES is refused before it is constructed."""

    def construct_mapping(self, node, deep=False):
        seen: dict = {}
        for k, _ in node.value:
            if not isinstance(k, yaml.ScalarNode):
                continue
            key = k.value
            if key in seen:
                raise SpecError(
                    f"duplicate key `{key}` at line {k.start_mark.line + 1} (first at line {seen[key]}): "
                    "a key may appear once per section"
                )
            seen[key] = k.start_mark.line + 1
        return super().construct_mapping(node, deep=deep)


SpecLoader.add_implicit_resolver("tag:yaml.org,2002:float", _FLOAT, list("-+0123456789."))


def _expanded_size(node: yaml.Node, memo: dict) -> int:
    """Nodes of the document with every alias expanded (memoized per node: linear time)."""
    key = id(node)
    if key in memo:
        return memo[key]
    memo[key] = 1  # a recursive alias counts once
    n = 1
    if isinstance(node, yaml.MappingNode):
        for k, v in node.value:
            n += _expanded_size(k, memo) + _expanded_size(v, memo)
            if n > MAX_NODES:
                break
    elif isinstance(node, yaml.SequenceNode):
        for v in node.value:
            n += _expanded_size(v, memo)
            if n > MAX_NODES:
                break
    memo[key] = n
    return n


def safe_load(text: str, source: str = "<spec>", loader_cls: type = SpecLoader) -> Any:
    """Parse a spec's YAML (see `SpecLoader`; `loader_cls` a subclass of it, e.g. with the
    `extends:` marker tags); SpecError names the line of a problem."""
    try:
        node = yaml.compose(text, Loader=loader_cls)
        if node is not None and _expanded_size(node, {}) > MAX_NODES:
            raise SpecError(f"the YAML expands to more than {MAX_NODES} nodes through aliases (an alias bomb?); a spec is a few hundred")
        loader = loader_cls(text)
        try:
            return loader.get_single_data()
        finally:
            loader.dispose()
    except SpecError as exc:
        raise SpecError(f"{source}: {exc}") from None


@dataclass
class LoadedSpec:
    """A validated spec with where it came from."""

    spec: Any
    path: Path | None
    raw: dict[str, Any]
    text: str
    overrides: list[str] = field(default_factory=list)
    touched: set = field(default_factory=set)

    @property
    def base_dir(self) -> Path:
        return self.path.parent if self.path is not None else Path.cwd()

    @property
    def source(self) -> str:
        return str(self.path) if self.path is not None else "<spec>"

    def locate(self, exc: Exception) -> SpecError:
        """A build error (`field.path: message`) as a spec error with the file and YAML line of
        the field, formatted like the schema's errors."""
        msg = str(exc)
        if msg.startswith(self.source + ":"):
            return exc if isinstance(exc, SpecError) else SpecError(msg)
        m = _FIELD.match(msg)
        if m is None:
            return SpecError(f"{self.source}: {msg}")
        path = tuple(int(p) if p.isdigit() else p for p in re.split(r"[.\[\]]+", m.group(1)) if p)
        if any(path[: len(t)] == t or t[: len(path)] == path for t in self.touched):
            at = "from --set"
        else:
            line = _Lines(self.text).find(path)
            at = f"line {line}" if line else "not in the file"
        return SpecError(f"{self.source}: invalid spec (1 error)\n  • {m.group(1)} ({at}): {m.group(2)}")


_SECTIONS = ("name", "description", "seed", "dtype", "plant", "initial_state", "disturbance", "policy", "estimator",
             "objective", "train", "eval", "log", "sweep")
_FIELD = re.compile(r"^((?:" + "|".join(_SECTIONS) + r")(?:\.[A-Za-z_]\w*|\[\d+\])*):\s+(.*)$", re.S)


class _Lines:
    """Map from a key path in the YAML document to its 1-based line number."""

    def __init__(self, text: str):
        self.lines: dict[tuple, int] = {}
        try:
            node = yaml.compose(text, Loader=SpecLoader)
            if node is not None and _expanded_size(node, {}) > MAX_NODES:
                node = None
        except (yaml.YAMLError, SpecError):
            node = None
        if node is not None:
            self._walk(node, ())

    def _walk(self, node: yaml.Node, path: tuple) -> None:
        self.lines[path] = node.start_mark.line + 1
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                key = k.value
                self.lines[path + (key,)] = k.start_mark.line + 1
                if isinstance(v, (yaml.MappingNode, yaml.SequenceNode)):
                    self._walk_children(v, path + (key,))
        elif isinstance(node, yaml.SequenceNode):
            self._walk_children(node, path)

    def _walk_children(self, node: yaml.Node, path: tuple) -> None:
        if isinstance(node, yaml.MappingNode):
            for k, v in node.value:
                self.lines[path + (k.value,)] = k.start_mark.line + 1
                self._walk_children(v, path + (k.value,))
        elif isinstance(node, yaml.SequenceNode):
            for i, item in enumerate(node.value):
                self.lines[path + (i,)] = item.start_mark.line + 1
                self._walk_children(item, path + (i,))

    def find(self, path: tuple) -> int | None:
        """Line of the deepest existing prefix of `path`."""
        path = tuple(path)
        if path[:2] == ("plant", "params") and path not in self.lines and ("plant", *path[2:]) in self.lines:
            path = ("plant", *path[2:])  # a plant parameter given next to `kind` (`{kind: gymnasium, id: ...}`)
        while path:
            if path in self.lines:
                return self.lines[path]
            path = path[:-1]
        return None


def parse_override(item: str) -> tuple[list[str], Any]:
    """`a.b.c=value` -> (["a", "b", "c"], parsed YAML value)."""
    if "=" not in item:
        raise SpecError(f"--set {item!r}: expected dotted.path=value, e.g. --set train.iterations=5")
    key, value = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise SpecError(f"--set {item!r}: empty field name in `{key}`")
    try:
        parsed = safe_load(value, f"--set {item!r}") if value.strip() else None
    except yaml.YAMLError as exc:
        raise SpecError(f"--set {item!r}: value is not valid YAML ({exc})") from None
    return key.split("."), parsed


def apply_overrides(raw: dict[str, Any], overrides: list[str]) -> tuple[dict[str, Any], set[tuple]]:
    out = copy.deepcopy(raw)
    touched: set[tuple] = set()
    for item in overrides:
        keys, value = parse_override(item)
        node = out
        for k in keys[:-1]:
            if not isinstance(node.get(k), dict):
                node[k] = {} if node.get(k) is None else node[k]
                if not isinstance(node[k], dict):
                    raise SpecError(f"--set {item!r}: `{k}` is not a section (it holds {node[k]!r})")
            node = node[k]
        node[keys[-1]] = value
        touched.add(tuple(keys))
    return out, touched


def _fmt_loc(loc: tuple) -> str:
    parts: list[str] = []
    for p in loc:
        if isinstance(p, int):
            parts.append(f"[{p}]")
        else:
            parts.append(("." if parts else "") + str(p))
    return "".join(parts) or "(top level)"


def _clean_loc(loc: tuple, raw: Any) -> tuple:
    """Drop pydantic's union-member tags (e.g. 'mpc', 'function-before[...]') from a location."""
    out: list = []
    node = raw
    for i, p in enumerate(loc):
        if isinstance(node, dict) and p not in node and p in (node.get("structure"), node.get("kind")):
            continue  # a discriminated union's member tag
        if isinstance(node, dict) and p not in node and i < len(loc) - 1 and p in member_tags():
            continue  # the tag of a member the section defaulted to (no `kind` written)
        if isinstance(node, dict) and p in node:
            out.append(p)
            node = node[p]
        elif isinstance(node, list) and isinstance(p, int) and p < len(node):
            out.append(p)
            node = node[p]
        elif isinstance(node, dict) or isinstance(node, list):
            if isinstance(p, str) and ("[" in p or p in ("constant", "uniform", "normal", "choice", "loguniform")):
                continue
            # a missing field: keep the name, stop descending
            out.append(p)
            node = None
        else:
            if isinstance(p, str) and "[" in p:
                continue
            out.append(p)
    return tuple(out)


def format_validation(exc: ValidationError, raw: dict, lines: _Lines, source: str, touched: set[tuple]) -> str:
    bullets: list[str] = []
    seen: set[str] = set()
    for e in exc.errors():
        loc = _clean_loc(tuple(e["loc"]), raw)
        msg = e["msg"].removeprefix("Value error, ")
        err = (e.get("ctx") or {}).get("error")
        if isinstance(err, PathError):
            loc = loc + err.path
            msg = err.msg
        if e["type"] == "extra_forbidden":
            msg = f"unknown field `{loc[-1]}`" + _allowed_fields(loc, raw, tuple(e["loc"]))
        elif e["type"] == "missing":
            msg = f"required field `{loc[-1]}` is missing"
        elif e["type"] == "literal_error":
            exp = (e.get("ctx") or {}).get("expected", "")
            msg = f"got {e['input']!r}; allowed: {exp}"
        elif "input" in e and not isinstance(e["input"], (dict, list)) and "given" not in msg and "got" not in msg:
            msg = f"{msg} (given: {e['input']!r})"
        where = _fmt_loc(loc)
        key = where + msg
        if key in seen:
            continue
        seen.add(key)
        if any(loc[: len(t)] == t for t in touched):
            at = "from --set"
        else:
            line = lines.find(loc)
            at = f"line {line}" if line else "not in the file"
        bullets.append(f"  • {where} ({at}): {msg}")
    return f"{source}: invalid spec ({len(bullets)} error{'s' if len(bullets) != 1 else ''})\n" + "\n".join(bullets)


def _allowed_fields(loc: tuple, raw: Any = None, given_loc: tuple = ()) -> str:
    """The known keys of the section that holds an unknown key, with a suggestion (of the union
    member the section's `kind`/`structure` names, else the member pydantic validated against:
    its tag in `given_loc`, pydantic's own location, e.g. a defaulted `kind`)."""
    from e2eqp_cli.errors import did_you_mean

    model: Any = schema.current()
    node = raw
    for j, p in enumerate(loc[:-1]):
        if isinstance(p, int):
            node = node[p] if isinstance(node, list) and p < len(node) else None
            continue
        fields = getattr(model, "model_fields", None)
        if not fields or p not in fields:
            return ""
        node = node.get(p) if isinstance(node, dict) else None
        ann = fields[p].annotation
        tag = next((node[k] for k in ("kind", "structure") if isinstance(node, dict) and k in node), None)
        model = model_of(ann, tag if tag is not None else loc_tag(given_loc, loc, j))
        if model is None:
            return ""
    fields = list(getattr(model, "model_fields", {}))
    if not fields:
        return ""
    return f"; allowed: {', '.join(fields)}.{did_you_mean(str(loc[-1]), fields)}"


def load_spec(path: str | Path | None = None, overrides: list[str] | None = None, *, text: str | None = None) -> LoadedSpec:
    """Read, override and validate a spec. Raises `SpecError` with a one-paragraph message."""
    overrides = list(overrides or [])
    source = str(path) if path is not None else "<spec>"
    if text is None:
        p = Path(path)  # type: ignore[arg-type]
        if not p.exists():
            raise SpecError(f"{source}: no such file (a spec is a YAML file, e.g. specs/di_h2.yaml)")
        if p.is_dir():
            raise SpecError(f"{source}: is a directory, expected a YAML spec file")
        text = p.read_text()
    try:
        from e2eqp_cli.spec_compose import load_composed  # `extends:` (merge rules there)

        raw = load_composed(text, path, source)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise SpecError(f"{source}: invalid YAML{where}: {problem}") from None
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise SpecError(f"{source}: a spec must be a YAML mapping of sections, got a {type(raw).__name__}")
    merged, touched = apply_overrides(raw, overrides)
    lines = _Lines(text)
    try:
        spec = schema.current().model_validate(merged)
    except ValidationError as exc:
        raise SpecError(format_validation(exc, merged, lines, source, touched)) from None
    return LoadedSpec(spec=spec, path=Path(path) if path is not None else None, raw=merged, text=text,
                      overrides=overrides, touched=touched)


class _Dumper(yaml.SafeDumper):
    """Block style for sections, flow style for lists of numbers (matrices stay readable)."""


def _repr_list(dumper: yaml.SafeDumper, data: list):
    flat = all(not isinstance(v, (dict, list)) for v in data)
    rows = all(isinstance(v, list) and all(not isinstance(a, (dict, list)) for a in v) for v in data) and data
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=bool(flat or rows))


_Dumper.add_representer(list, _repr_list)


def resolved_yaml(spec: Any) -> str:
    """The spec with every default filled in, as YAML."""
    data = spec.model_dump(mode="json")
    return yaml.dump(data, Dumper=_Dumper, sort_keys=False, default_flow_style=False, width=100)
