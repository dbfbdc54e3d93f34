"""Resuming a run: the resolved spec of the run and of now may differ only in a larger
train.iterations (and in file references that name files of the same content). Re-exported by
`runs`."""

from __future__ import annotations

from pathlib import Path

from e2eqp_cli.errors import SpecError


def _same_file_ref(key: tuple, va, vb, base: Path | None) -> bool:
    """Two values of a file reference (plant.model, policy.problem `file:function`) that name files
    of the same content (relative paths against the run directory `base`): not a difference."""
    if base is None or key not in (("plant", "params", "model"), ("plant", "model"), ("policy", "problem")):
        return False
    if not (isinstance(va, str) and isinstance(vb, str)):
        return False
    if key == ("policy", "problem"):
        (fa, _, na), (fb, _, nb) = va.rpartition(":"), vb.rpartition(":")
        if na != nb:
            return False
        va, vb = fa, fb
    pa, pb = (Path(v) if Path(v).is_absolute() else Path(base) / v for v in (va, vb))
    return pa.is_file() and pb.is_file() and pa.read_bytes() == pb.read_bytes()



def _flatten(d, prefix=()):
    if isinstance(d, dict):
        out = {}
        for k, v in d.items():
            out.update(_flatten(v, prefix + (k,)))
        if not d:
            out[prefix] = {}
        return out
    return {prefix: d}


def resume_differences(old_resolved: str, new_resolved: str, base: Path | None = None) -> tuple[list[str], dict | None]:
    """Compare two resolved specs: (fields that differ other than an extension of
    train.iterations, {"from": n, "to": m} when train.iterations grows). A file reference whose two
    values name identical files (relative ones against the run directory `base`) does not differ."""
    import yaml

    a = _flatten(yaml.safe_load(old_resolved) or {})
    b = _flatten(yaml.safe_load(new_resolved) or {})
    diffs, ext = [], None
    for k in sorted(set(a) | set(b), key=str):
        va, vb = a.get(k, "<absent>"), b.get(k, "<absent>")
        if va == vb or _same_file_ref(k, va, vb, base):
            continue
        if k == ("train", "iterations") and isinstance(va, int) and isinstance(vb, int) and vb > va:
            ext = {"from": va, "to": vb}
            continue
        diffs.append(f"{'.'.join(map(str, k))}: {va!r} in the run, {vb!r} now")
    return diffs, ext


def check_resume(old_resolved: str, new_resolved: str, run_path: Path) -> dict | None:
    """Refuse a resume whose spec differs from the run's in anything but a larger train.iterations."""
    diffs, ext = resume_differences(old_resolved, new_resolved, run_path)
    if diffs:
        raise SpecError(f"--resume {run_path}: the spec differs from the run's in {len(diffs)} field"
                        f"{'s' if len(diffs) != 1 else ''} (only a larger train.iterations may change):\n"
                        + "\n".join(f"  • {d}" for d in diffs))
    return ext

