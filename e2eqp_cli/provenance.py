"""What made a run: the command line, the package version, the git commit (run.json, MCAP
metadata). Re-exported by `runs`."""

from __future__ import annotations

import datetime as _dt
import os
import sys
from pathlib import Path


def git_commit() -> str | None:
    import subprocess

    root = Path(__file__).resolve().parent.parent
    if not (root / ".git").exists():
        return None
    try:
        r = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    if r.returncode != 0:
        return None
    commit = r.stdout.strip()
    try:
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        dirty = ""
    return commit + ("-dirty" if dirty else "")


def package_version() -> str:
    from e2eqp_cli import __version__

    try:
        import importlib.metadata as md

        return md.version("e2eqp-cli")
    except Exception:  # noqa: BLE001 - not installed: the source tree's version
        return __version__


def origin_record(loaded=None, overrides: list[str] | None = None) -> dict:
    """What made a run: the command line, package version, git commit, the spec's path."""
    return {
        "command": list(sys.argv), "cwd": os.getcwd(), "e2eqp_version": package_version(), "git_commit": git_commit(),
        "python": sys.version.split()[0],
        "spec_path": str(Path(loaded.path).resolve()) if loaded is not None and loaded.path is not None else None,
        "overrides": list(overrides or []),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(),
    }


def provenance_metadata() -> dict[str, str]:
    """MCAP metadata for a log written now: command line, version, commit."""
    return {"command": " ".join(sys.argv), "e2eqp_version": package_version(), "git_commit": git_commit() or "none"}

