"""Run directories: runs/<spec name>/<UTC timestamp>/ with spec.yaml, resolved.yaml,
metrics.jsonl, checkpoint.pt, rollouts.mcap, eval.json, figures/. Every file is written so that
an interrupted run keeps what it had: metrics are appended and flushed per line, checkpoints and
JSON files are replaced atomically."""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
from pathlib import Path

from e2eqp_cli.errors import SpecError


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
    eval_json = property(lambda self: self.path / "eval.json")
    figures = property(lambda self: self.path / "figures")

    @classmethod
    def create(cls, root: Path, name: str, spec_text: str, resolved_text: str, overrides: list[str]) -> RunDir:
        stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S%fZ")
        base = Path(root) / name
        path = base / stamp
        i = 1
        while path.exists():
            path = base / f"{stamp}-{i}"
            i += 1
        path.mkdir(parents=True)
        run = cls(path)
        header = "".join(f"# --set {o}\n" for o in overrides)
        run.spec.write_text(header + spec_text)
        run.resolved.write_text(resolved_text)
        run.figures.mkdir(exist_ok=True)
        return run

    def append_metrics(self, row: dict) -> None:
        with open(self.metrics, "a") as fh:
            fh.write(json.dumps(row) + "\n")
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
        atomic_write_text(path, json.dumps(data, indent=2, default=float))


def atomic_write_text(path: Path, text: str) -> None:
    tmp = Path(str(path) + ".tmp")
    with open(tmp, "w") as fh:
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
    base = Path(root) / name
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
    raise SpecError(f"{target}: no such run directory or spec file")
