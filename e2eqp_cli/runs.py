"""Run directories: runs/<spec name>/<UTC timestamp>/ with spec.yaml, resolved.yaml,
metrics.jsonl, checkpoint.pt, rollouts.mcap, run.json (command line, versions, git commit, copied
user code with its hash), eval-*.json, figures/. Every file is written so that an interrupted run
keeps what it had: metrics are appended and flushed per line (a line cut by a kill is repaired on
resume), checkpoints and JSON files are replaced atomically. JSON is strict (null for NaN or inf).
One process writes a run directory at a time (`RunDir.lock`)."""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import stat
from pathlib import Path

from e2eqp_cli.errors import E2EQPError, SpecError

# re-exported: their homes are provenance.py, run_code.py and resume.py
from e2eqp_cli.provenance import git_commit, origin_record, package_version, provenance_metadata  # noqa: F401
from e2eqp_cli.resume import check_resume, resume_differences  # noqa: F401
from e2eqp_cli.run_code import (  # noqa: F401
    check_user_code,
    copy_user_code,
    localize_references,
    run_user_code,
    sha256_file,
    user_code_path,
    user_code_ref,
)

#: a spec is a small text file; anything larger is refused before it is read (`/dev/zero`, a log)
MAX_SPEC_BYTES = 4 << 20


def package_versions() -> dict[str, str]:
    """Installed versions of this package and of the libraries a run's numbers depend on."""
    import importlib.metadata as md

    out = {}
    for pkg in ("e2eqp-cli", "torch", "numpy", "cvxpy", "clarabel", "control", "scipy", "mcap"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def spec_hash(resolved_text: str) -> str:
    return hashlib.sha256(resolved_text.encode()).hexdigest()[:16]


class RunDir:
    def __init__(self, path: Path):
        self.path = Path(path)

    # ------------------------------------------------------------------ layout
    spec = property(lambda self: self.path / "spec.yaml")
    resolved = property(lambda self: self.path / "resolved.yaml")
    metrics = property(lambda self: self.path / "metrics.jsonl")
    checkpoint = property(lambda self: self.path / "checkpoint.pt")
    mcap = property(lambda self: self.path / "rollouts.mcap")

    @property
    def eval_json(self) -> Path:
        """The newest evaluation of the run (`eval-<trained|untrained>-fleet<n>-seed<s>[...].json`;
        each `e2eqp eval` writes its own), or `eval.json` of a run made before evaluations were named."""
        evals = sorted(self.path.glob("eval-*.json"), key=lambda p: p.stat().st_mtime)
        return evals[-1] if evals else self.path / "eval.json"
    figures = property(lambda self: self.path / "figures")
    origin = property(lambda self: self.path / "run.json")

    @classmethod
    def create(cls, root: Path, name: str, spec_text: str, resolved_text: str, overrides: list[str],
               loaded=None) -> RunDir:
        stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")
        base = runs_base(root, name, loaded)
        path = base / stamp
        i = 1
        while True:
            try:
                _mkdir_out(base)
                path.mkdir()
                break
            except FileExistsError:  # another process took this stamp
                path = base / f"{stamp}-{i}"
                i += 1
        run = cls(path)
        run.lock()
        header = "".join(f"# --set {o}\n" for o in overrides)
        if loaded is not None and getattr(loaded, "path", None) is not None:  # `extends` resolved: the run reads no parent file
            from e2eqp_cli.spec_compose import self_contained_text

            spec_text = self_contained_text(spec_text, loaded.path)
        run.spec.write_text(header + spec_text)
        run.resolved.write_text(resolved_text)
        run.figures.mkdir(exist_ok=True)
        run.write_json(run.origin, origin_record(loaded, overrides))
        if loaded is not None:
            copy_user_code(run, loaded)
            localize_references(run, loaded)
        return run

    # ------------------------------------------------------------------ one writer
    def lock(self) -> None:
        """Hold an exclusive lock on the run directory for the rest of this process (released when
        it exits, even by a kill); a second writer is refused with the holder's pid."""
        import fcntl

        held = _LOCKS.get(self.path.resolve())
        if held is not None:
            return
        fh = open(self.path / ".lock", "a+")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.seek(0)
            pid = fh.read().strip() or "?"
            fh.close()
            raise E2EQPError(f"{self.path}: another e2eqp process (pid {pid}) is writing this run directory; "
                             "wait for it to finish (one writer per run)") from None
        fh.seek(0)
        fh.truncate()
        fh.write(str(os.getpid()))
        fh.flush()
        _LOCKS[self.path.resolve()] = fh

    def unlock(self) -> None:
        fh = _LOCKS.pop(self.path.resolve(), None)
        if fh is not None:
            fh.close()

    def repair_metrics(self) -> int:
        """Cut metrics.jsonl after its last complete JSON line (a kill can leave half a line);
        returns the number of bytes removed."""
        if not self.metrics.exists():
            return 0
        data = self.metrics.read_bytes()
        good = 0
        for line in data.splitlines(keepends=True):
            if not line.endswith(b"\n"):
                break
            try:
                json.loads(line)
            except ValueError:
                break
            good += len(line)
        if good < len(data):
            atomic_write_text(self.metrics, data[:good].decode())
        return len(data) - good

    def append_metrics(self, row: dict) -> None:
        with open(self.metrics, "a") as fh:
            fh.write(json.dumps(strict_json(row), allow_nan=False) + "\n")
            fh.flush()

    def read_metrics(self) -> list[dict]:
        if not self.metrics.exists():
            return []
        rows = []
        for line in self.metrics.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                break  # a line cut by a kill: everything before it is intact
        return rows

    def write_json(self, path: Path, data: dict) -> None:
        atomic_write_text(path, dumps_strict(data))


_LOCKS: dict[Path, object] = {}


def release_locks() -> None:
    """Release every run-directory lock this process holds (the end of a command)."""
    for fh in _LOCKS.values():
        fh.close()
    _LOCKS.clear()


def strict_json(obj):
    """The same data with every non-finite float as None and numpy scalars as Python numbers, so
    that the file is strict JSON (no NaN / Infinity tokens)."""
    if isinstance(obj, dict):
        return {str(k): strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, int):
        return obj
    try:
        f = float(obj)
    except (TypeError, ValueError):
        return str(obj)
    if hasattr(obj, "dtype") and getattr(obj.dtype, "kind", "f") in "iub" and f.is_integer():
        return int(f)
    return f if math.isfinite(f) else None


def dumps_strict(data, indent: int | None = 2) -> str:
    return json.dumps(strict_json(data), indent=indent, allow_nan=False)


def atomic_write_text(path: Path, text: str) -> None:
    tmp = Path(str(path) + f".{os.getpid()}.tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def atomic_torch_save(obj, path: Path) -> None:
    import torch

    tmp = Path(str(path) + ".tmp")
    with open(tmp, "wb") as fh:
        torch.save(obj, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def runs_of(root: Path, name: str) -> list[Path]:
    base = runs_base(root, name)
    if not base.is_dir():
        return []
    return sorted(p for p in base.iterdir() if p.is_dir() and (p / "resolved.yaml").exists())


def resolve_target(target: Path, root: Path) -> tuple[Path | None, Path | None]:
    """A run directory or a spec file -> (run_dir or None, spec path or None)."""
    target = Path(target)
    if target.is_dir():
        if not (target / "resolved.yaml").exists():
            raise SpecError(f"{target}: not a run directory (no resolved.yaml); give a run directory or a spec file")
        return target, None
    if target.is_file():
        return None, target
    if target.exists():
        raise SpecError(f"{target}: not a regular file or a run directory (a FIFO, device or socket); give a run directory or a spec file")
    raise SpecError(f"{target}: no such run directory or spec file")


# ---------------------------------------------------------------------- inputs and paths
def _field_error(loaded, path: tuple, msg: str) -> SpecError:
    """A SpecError worded like the schema's: file, field path, YAML line."""
    from e2eqp_cli.config.loader import _Lines

    source = str(loaded.path) if loaded is not None and loaded.path is not None else "<spec>"
    field = ".".join(str(p) for p in path)
    at = "not in the file"
    if loaded is not None:
        if any(o.split("=", 1)[0].strip() == field for o in loaded.overrides):
            at = "from --set"
        else:
            line = _Lines(loaded.text).find(path)
            at = f"line {line}" if line else at
    return SpecError(f"{source}: invalid spec (1 error)\n  • {field} ({at}): {msg}")


def runs_base(root: Path, name: str, loaded=None) -> Path:
    """root/name, refusing a name that would leave root (`.`, `..`, separators)."""
    if name in ("", ".", "..") or "/" in name or "\\" in name or name.startswith("."):
        raise _field_error(loaded, ("name",), f"{name!r} is not a usable run name: it must not start with `.` "
                           "(runs go to --out/<name>/, and `.` / `..` would leave that folder)")
    return Path(root) / name


def _mkdir_out(base: Path) -> None:
    try:
        base.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SpecError(f"--out {base.parent}: cannot create the run folder {base}: {exc.strerror or exc}") from None


def read_spec_file(path: Path) -> str:
    """The text of a spec file, refusing what is not a small UTF-8 regular file before reading it
    (a FIFO would block forever, /dev/zero would never end)."""
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise SpecError(f"{p}: no such file (a spec is a YAML file, e.g. specs/di_h2.yaml)") from None
    except OSError as exc:
        raise SpecError(f"{p}: cannot read ({exc.strerror or exc})") from None
    if stat.S_ISDIR(st.st_mode):
        raise SpecError(f"{p}: is a directory, expected a YAML spec file")
    if not stat.S_ISREG(st.st_mode):
        raise SpecError(f"{p}: not a regular file (a FIFO, device or socket); a spec is a YAML file")
    if st.st_size > MAX_SPEC_BYTES:
        raise SpecError(f"{p}: {st.st_size} bytes; a spec is a small YAML file (at most {MAX_SPEC_BYTES >> 20} MiB)")
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise SpecError(f"{p}: cannot read ({exc.strerror or exc})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise SpecError(f"{p}: not UTF-8 text (byte 0x{data[exc.start]:02x} at line {line}); save the spec as UTF-8") from None
    bad = _CONTROL.search(text)
    if bad:
        line = text.count("\n", 0, bad.start()) + 1
        col = bad.start() - (text.rfind("\n", 0, bad.start()) + 1) + 1
        raise SpecError(f"{p}: invalid YAML at line {line}, column {col}: control character U+{ord(bad.group()):04X} "
                        "(a spec is plain text)")
    return text


#: C0 controls other than tab, LF, CR, and DEL: YAML forbids them
_CONTROL = __import__("re").compile("[\x00-\x08\x0b\x0c\x0e-\x1f\x7f]")


def load_checkpoint(path: Path) -> dict:
    """torch.load with weights_only=True (a planted pickle cannot run code); a foreign or
    truncated file is a one-line SpecError."""
    import pickle
    import zipfile

    import torch

    path = Path(path)
    try:
        ck = torch.load(path, weights_only=True, map_location="cpu")
    except (pickle.UnpicklingError, RuntimeError, EOFError, zipfile.BadZipFile, ValueError, KeyError, AttributeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise SpecError(f"{path}: not a usable e2eqp checkpoint (truncated, foreign, or holding objects other "
                        f"than tensors and plain data: {first[:200]})") from None
    except OSError as exc:
        raise SpecError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if not isinstance(ck, dict) or "model" not in ck:
        raise SpecError(f"{path}: not an e2eqp checkpoint (no `model` entry)")
    return ck

