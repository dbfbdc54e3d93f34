"""The corpus (tests/cli/cli_corpus.py): every bad input exits 2 with the file, the field and the line
(or "from --set"), never a traceback, an "internal error" or a hang; every valid one exits 0.
In-process (the promise is about messages and codes; test_safety.py runs the CLI process itself
for the input classes where the process matters)."""

from __future__ import annotations

import os
import signal
import time

import pytest
from cli_corpus import all_cases
from cli_helpers import invoke

CASES = all_cases()
LIMIT_S = 10


def test_the_corpus_is_large_and_covers_every_section():
    bad = [c for c in CASES if c.exit != 0]
    assert len(bad) >= 150, len(bad)
    ids = " ".join(c.id for c in bad)
    for section in ("name", "seed", "plant", "initial_state", "disturbance", "policy", "estimator", "objective", "train",
                    "eval", "log", "sweep", "dtype"):
        assert f"-{section}" in ids or f"{section}." in ids or f"-{section}." in ids, section
    for structure in ("projection", "mlp", "mpc", "deepc", "cvxpy", "linear_gain"):
        assert any(structure in c.id or (isinstance(c.text, str) and f"structure: {structure}" in c.text) for c in bad), structure


class _Hang(Exception):
    pass


def _alarm(signum, frame):
    raise _Hang(f"no answer within {LIMIT_S} s")


def _params():
    for c in CASES:
        marks = [pytest.mark.xfail(strict=True, reason=c.xfail)] if c.xfail else []
        yield pytest.param(c, id=c.id, marks=marks)


@pytest.mark.parametrize("case", list(_params()))
def test_corpus_case(case, tmp_path):
    spec = tmp_path / f"{case.id.replace('/', '_')[:80]}.yaml"
    if case.special == "fifo":
        os.mkfifo(spec)
    elif isinstance(case.text, bytes):
        spec.write_bytes(case.text)
    elif case.text is not None:
        spec.write_text(case.text)
    argv = [a.replace("{spec}", str(spec)).replace("{tmp}", str(tmp_path)) for a in case.argv]
    if case.argv[0] in ("train", "eval") and "--out" not in case.argv and "--resume" not in case.argv:
        argv += ["--out", str(tmp_path / "runs")]
    if case.process:
        import subprocess
        import sys

        from cli_helpers import ROOT

        t0 = time.perf_counter()
        try:
            r = subprocess.run([sys.executable, "-m", "e2eqp_cli", *argv], capture_output=True, text=True,
                               timeout=LIMIT_S, cwd=ROOT, env={**os.environ, "COLUMNS": "200"})
        except subprocess.TimeoutExpired:
            pytest.fail(f"no answer within {LIMIT_S} s")
        out, code = r.stdout + r.stderr, r.returncode
    else:
        # a backstop only (a hang fails here instead of blocking the suite); the limit is asserted below
        old = signal.signal(signal.SIGALRM, _alarm)
        signal.alarm(6 * LIMIT_S)
        t0 = time.perf_counter()
        try:
            res = invoke(*argv, env={"COLUMNS": "200"})
        finally:
            signal.alarm(0)
            signal.signal(signal.SIGALRM, old)
        out, code = res.output, res.exit_code
        assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)
    assert time.perf_counter() - t0 < LIMIT_S
    assert "Traceback" not in out and "internal error" not in out, out
    assert code == case.exit, out
    flat = " ".join(out.split())
    for e in case.expect:
        e = e.replace("{spec}", str(spec))
        assert e in out or " ".join(e.split()) in flat, f"missing {e!r} in:\n{out}"
