"""Output that is not a terminal: plain progress lines, no line broken inside a value; --version."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

from cli_helpers import ROOT, SPEC


def test_train_prints_plain_progress_lines_and_records_its_command_line(tmp_path):
    out = tmp_path / ("a-long-folder-name-" * 6) / "runs"  # the final line is far wider than 80 columns
    env = {**os.environ, "E2EQP_PROGRESS_EVERY": "0", "COLUMNS": "80"}
    args = [sys.executable, "-m", "e2eqp_cli", "train", str(SPEC), "--out", str(out), "--set", "train.iterations=3"]
    r = subprocess.run(args, capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    prog = [l for l in lines if "iteration" in l]
    assert len(prog) == 3, r.stdout
    pat = re.compile(r"training di_projection: iteration (\d)/3  loss [-+0-9.e]+  elapsed [0-9.]+ s  ETA (\d+|\?) s?\s*QP failures \d+$")
    assert [int(pat.match(l).group(1)) for l in prog] == [1, 2, 3], prog
    done = [l for l in lines if l.startswith("done: ")]
    assert len(done) == 1 and str(out) in done[0] and "final loss" in done[0]  # one unbroken line
    run = next((out / "di_projection").iterdir())
    rec = json.loads((run / "run.json").read_text())
    assert rec["command"][1:] == args[3:] and rec["e2eqp_version"]


def test_quiet_prints_no_progress(tmp_path):
    r = subprocess.run([sys.executable, "-m", "e2eqp_cli", "train", str(SPEC), "--out", str(tmp_path), "-q",
                        "--set", "train.iterations=2"], capture_output=True, text=True, timeout=120, cwd=ROOT,
                       env={**os.environ, "E2EQP_PROGRESS_EVERY": "0"})
    assert r.returncode == 0 and "iteration" not in r.stdout


def test_terminal_progress_bar_has_an_eta(monkeypatch):
    import io
    import time

    from rich.console import Console

    from e2eqp_cli import cli

    buf = io.StringIO()
    monkeypatch.setattr(cli, "err", Console(file=buf, force_terminal=True, width=200, color_system=None))
    p = cli._progress(False, 4, "training x")
    p.tty = True
    with p as cb:
        for i in range(1, 4):
            time.sleep(0.05)
            cb(i, {"loss": 1.5, "qp_failures": 2})
    text = buf.getvalue()
    assert "ETA" in text and re.search(r"ETA \d+:\d\d:\d\d", text) and "QP failures 2" in text, text[-300:]


def test_version():
    from e2eqp_cli.runs import package_version

    r = subprocess.run([sys.executable, "-m", "e2eqp_cli", "--version"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == f"e2eqp {package_version()}"
