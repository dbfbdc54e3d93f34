"""The progress display of `e2eqp train` (a rich bar on a terminal, a line every few seconds
otherwise)."""

from __future__ import annotations

import os
import sys


class _progress:
    """Progress fed by the trainer's `progress(step, metrics)` callback: a rich bar with an ETA on a
    terminal (stderr); otherwise a plain line on stdout every few seconds (iteration, loss,
    elapsed, ETA, QP failures), so that a log file or CI shows where a run is."""

    def __init__(self, quiet: bool, total: int, title: str, every_s: float | None = None):
        self.quiet = quiet
        self.tty = sys.stderr.isatty()
        self.total = total
        self.title = title
        self.every_s = every_s if every_s is not None else float(os.environ.get("E2EQP_PROGRESS_EVERY", "5") or 5)

    def __enter__(self):
        if self.quiet:
            return lambda step, metrics: None
        if not self.tty:
            return self._plain()
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        from e2eqp_cli.cli import err

        self._p = Progress(
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            TextColumn("ETA"), TimeRemainingColumn(), TextColumn("loss {task.fields[loss]}  QP failures {task.fields[qpf]}"),
            console=err, transient=False,
        )
        self._p.start()
        task = self._p.add_task(self.title, total=self.total, loss="—", qpf=0)

        def cb(step: int, metrics: dict) -> None:
            loss = metrics.get("loss")
            self._p.update(task, completed=step, loss=f"{loss:.5g}" if isinstance(loss, float) else "—",
                           qpf=metrics.get("qp_failures", 0))

        return cb

    def _plain(self):
        import time

        t0 = time.perf_counter()
        state = {"last": -1e9, "first": None, "qpf": 0}

        def cb(step: int, metrics: dict) -> None:
            now = time.perf_counter()
            if state["first"] is None:  # the step before the first report (a resumed run starts late)
                state["first"] = (step - 1, t0)
            state["qpf"] += int(metrics.get("qp_failures", 0) or 0)
            if now - state["last"] < self.every_s and step < self.total:
                return
            state["last"] = now
            s0, t_first = state["first"]
            done = step - s0
            rate = (now - t_first) / done if done > 0 else None
            eta = f"{rate * (self.total - step):.0f} s" if rate is not None and step < self.total else ("0 s" if step >= self.total else "?")
            loss = metrics.get("loss")
            loss_s = f"{loss:.6g}" if isinstance(loss, float) else "n/a"
            sys.stdout.write(f"{self.title}: iteration {step}/{self.total}  loss {loss_s}  elapsed {now - t0:.1f} s  "
                             f"ETA {eta}  QP failures {state['qpf']}\n")
            sys.stdout.flush()

        return cb

    def __exit__(self, *exc):
        if not self.quiet and self.tty:
            self._p.stop()
        return False
