"""The exception hierarchy. Library code raises these; only the CLI turns them into exit codes."""

from __future__ import annotations


class E2EQPError(Exception):
    """Base class of every error this package raises on purpose."""


class SpecError(E2EQPError, ValueError):
    """A spec (or a command-line override of one) is invalid. The CLI exits with code 2."""


class ShapeError(E2EQPError, ValueError):
    """Tensors passed to a function have inconsistent shapes; the message names the argument."""


class NonFiniteError(E2EQPError, ValueError):
    """QP data holds NaN or inf (e.g. a diverged θ made H non-finite); the message names the argument."""


class SolverError(E2EQPError, RuntimeError):
    """A solver could not produce a usable answer (only raised outside batched solves)."""


class RunError(E2EQPError, RuntimeError):
    """A run failed: diverged, or too many QP failures. The CLI exits with code 1."""


def did_you_mean(name: str, known: list[str] | tuple[str, ...]) -> str:
    """Return ' Did you mean `x`?' for the closest known name, or '' when none is close."""
    import difflib

    close = difflib.get_close_matches(name, list(known), n=1, cutoff=0.6)
    if not close and name:
        close = [k for k in known if k.startswith(name) or name.startswith(k)][:1]
    return f" Did you mean `{close[0]}`?" if close else ""
