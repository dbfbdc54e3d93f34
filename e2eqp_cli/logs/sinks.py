"""Where ML users look: `metrics.csv` (every run, written with the csv module) and TensorBoard
event files under `tensorboard/` (with `log.tensorboard: true`, written by
`torch.utils.tensorboard.SummaryWriter`): per iteration the scalars of the metrics row (loss,
J mean/max, gradient norm, step time, QP failures), the learned parameters as the QP uses them
(weights, not their logarithms; scalars for small ones, histograms for large ones every
`log.every` iterations), and at the end the run's training-curve figure.

The trainer calls `progress(step, row)` after every iteration; `metric_sinks` wraps that callback,
so the training loop needs one line to feed every sink.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

SCALARS = ("loss", "J_mean", "J_max", "grad_norm", "time_s", "qp_failures", "failed_rollouts", "T", "lr_scale")
#: parameters with at most this many entries are logged as scalars, larger ones as histograms
SCALAR_MAX = 16


def _flat_parameters(exp) -> dict[str, list[float]]:
    """name -> flat values of the learned θ in readable form (see `analyze.readable_parameters`)."""
    import numpy as np

    from e2eqp_cli.analyze import readable_parameters

    out = {}
    for name, e in readable_parameters(exp).items():
        if not e["learned"]:
            continue
        vals = e["diag"] if "diag" in e else e["value"]
        out[name + (".diag" if "diag" in e else "")] = np.asarray(vals, dtype=float).reshape(-1).tolist()
    return out


class MetricSinks:
    def __init__(self, spec, run, exp, tensorboard: bool, iterations: int):
        self.spec, self.run, self.exp, self.iterations = spec, run, exp, iterations
        self.csv_path = Path(run.path) / "metrics.csv"
        self._fh = None
        self._csv = None
        self.tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(log_dir=str(Path(run.path) / "tensorboard"), flush_secs=30)
            self.tb.add_text("spec", "```yaml\n" + Path(run.resolved).read_text() + "\n```", 0)

    def log(self, it: int, row: dict) -> None:
        params = _flat_parameters(self.exp)
        flat = {k: row[k] for k in SCALARS if isinstance(row.get(k), (int, float)) and not isinstance(row.get(k), bool)}
        small = {f"{k}[{i}]" if len(v) > 1 else k: x for k, v in params.items() if len(v) <= SCALAR_MAX for i, x in enumerate(v)}
        self._write_csv({"iteration": it, **flat, **{f"theta.{k}": v for k, v in small.items()},
                         "skipped": row.get("skipped", "")})
        if self.tb is not None:
            for k, v in flat.items():
                if math.isfinite(float(v)):
                    self.tb.add_scalar(f"train/{k}", float(v), it)
            for k, v in small.items():
                self.tb.add_scalar(f"theta/{k}", float(v), it)
            if it % self.spec.log.every == 0 or it == self.iterations - 1:
                import numpy as np

                for k, v in params.items():
                    if len(v) > SCALAR_MAX:
                        self.tb.add_histogram(f"theta/{k}", np.asarray(v), it)
        if it == self.iterations - 1:
            self.close()

    def _write_csv(self, rec: dict) -> None:
        if self._csv is None:
            new = not self.csv_path.exists() or self.csv_path.stat().st_size == 0
            self._fh = open(self.csv_path, "a", newline="")
            if new:
                self._fields = list(rec)
            else:  # a resumed run keeps the columns it started with
                with open(self.csv_path, newline="") as fh:
                    self._fields = next(csv.reader(fh))
            self._csv = csv.DictWriter(self._fh, fieldnames=self._fields, extrasaction="ignore", restval="")
            if new:
                self._csv.writeheader()
        self._csv.writerow(rec)
        self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh, self._csv = None, None
        if self.tb is not None:
            try:
                import matplotlib.image

                from e2eqp_cli.report import training_curve

                img = matplotlib.image.imread(training_curve(self.run))
                self.tb.add_image("figures/training_curve", img[..., :3], self.iterations, dataformats="HWC")
            finally:
                self.tb.close()
                self.tb = None


def metric_sinks(spec, run, exp, progress, *, iterations: int):
    """Wrap the trainer's `progress(step, row)` callback so every row also goes to the sinks."""
    sinks = MetricSinks(spec, run, exp, bool(getattr(spec.log, "tensorboard", False)), iterations)

    def cb(step: int, row: dict) -> None:
        sinks.log(step - 1, row)
        progress(step, row)

    cb.sinks = sinks
    return cb
