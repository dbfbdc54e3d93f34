"""Training: one pure step, and the driver around it that owns the run directory.

`train_step` is one iteration of the paper's loop (rollout, L = ρ_p(ρ_w(J)), backward, guard,
clip, learning-rate schedule, optimizer step) and returns one metrics row; it touches no file.
`run_training` is the driver: it creates (or resumes) the run directory, draws the batches, calls
the step, and writes metrics per iteration, periodic checkpoints and the MCAP of a few rollouts,
so an interrupted run keeps everything it had written and `--resume RUN` continues from the last
checkpoint exactly (the same θ as a run that was never interrupted). The trainer never prints: it
calls `progress(step, metrics)`.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from e2eqp_cli.errors import NonFiniteError, RunError, SpecError
from e2eqp_cli.logs.rollouts import log_rollouts
from e2eqp_cli.objective import batch_loss
from e2eqp_cli.runs import RunDir, atomic_torch_save, atomic_write_text, package_versions
from e2eqp_cli.sampling import rollouts_per_plant, sample_batch

#: θ with at most this many entries is written into every metrics row (`params`), so that the
#: history of a small policy (e.g. an MPC's Q, R, P) can be replayed after training.
SMALL_THETA = 64

#: consecutive skipped steps after which a run has diverged.
MAX_CONSECUTIVE_SKIPS = 10


@dataclass
class TrainResult:
    run_dir: Path
    final_loss: float
    wall_s: float
    iterations: int
    notes: list[str] = field(default_factory=list)


def horizon_at(spec, it: int) -> int:
    cur = spec.train.curriculum
    if cur is None:
        return spec.objective.horizon
    acc = 0
    for T, n in zip(cur.horizons, cur.iterations):
        acc += n
        if it < acc:
            return T
    return cur.horizons[-1]


def make_optimizer(spec, params):
    t = spec.train
    plist = list(params.values())
    if not plist:
        return None
    if t.optimizer == "adam":
        return torch.optim.Adam(plist, lr=t.lr)
    if t.optimizer == "adamw":
        return torch.optim.AdamW(plist, lr=t.lr)
    return torch.optim.SGD(plist, lr=t.lr, momentum=0.9)


def lr_factor(spec, it: int) -> float:
    t = spec.train
    n = max(1, t.iterations)
    if t.lr_schedule == "cosine":
        return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(it, n) / n))
    if t.lr_schedule == "step":
        return 0.1 ** (3 * it // n) if it < n else 0.001
    return 1.0


@dataclass
class StepResult:
    """One iteration: its metrics row (with `skipped` when no step was taken), the trajectory and
    the per-rollout losses (for the MCAP log)."""

    row: dict
    traj: object
    J: torch.Tensor

    @property
    def skipped(self) -> str | None:
        return self.row.get("skipped")


def _finite_stat(J: torch.Tensor, fn) -> float | None:
    Jd = J.detach()
    fin = torch.isfinite(Jd)
    return float(fn(Jd[fin])) if bool(fin.any()) else None


def train_step(exp, opt, params: dict, batch, T: int, *, it: int, lr_scale: float = 1.0,
               gen: torch.Generator | None = None) -> StepResult:
    """One training iteration on `batch`: roll out, L, gradient, guard, clip, schedule, step.

    The gradient is backpropagated through the closed loop (`train.gradient: analytic`) or
    estimated from perturbed rollouts (`es`, `spsa`: e2eqp_cli/gradients.py, perturbations drawn
    from `gen`). The step is skipped (θ and the optimizer untouched) when L is not finite, when
    more than `train.max_qp_failures` of the rollouts failed, or when a gradient is not finite.
    """
    spec = exp.spec
    est = None
    try:
        if spec.train.gradient.kind == "analytic":
            L, J, traj, n_bad = batch_loss(exp, batch, T)
        else:  # a black-box estimate from perturbed rollouts; L, J at θ itself
            from e2eqp_cli.gradients import estimate_gradient

            est = estimate_gradient(exp, batch, T, gen)
            L, J, traj, n_bad = est.L, est.J, est.traj, est.n_failed
    except NonFiniteError as exc:  # θ itself diverged (e.g. H non-finite): no rollout to score
        row = {"iteration": it, "loss": None, "T": T, "qp_failures": 0, "failed_rollouts": batch.x0.shape[0],
               "J_mean": None, "J_max": None, "skipped": f"non-finite QP data from θ ({exc})"}
        return StepResult(row=row, traj=None, J=None)
    row = {"iteration": it, "loss": float(L.detach()), "T": T, "qp_failures": traj.qp_failures,
           "failed_rollouts": n_bad, "J_mean": _finite_stat(J, torch.mean), "J_max": _finite_stat(J, torch.max)}
    if est is not None:
        row.update(est.metrics)
    if 0 < sum(p.numel() for p in params.values()) <= SMALL_THETA:
        # θ at which this row's loss was evaluated (before the step), for gain histories
        row["params"] = {k: v.detach().cpu().reshape(-1).tolist() for k, v in params.items()}
    if not torch.isfinite(L):
        row["skipped"] = "non-finite loss"
    elif n_bad / J.numel() > spec.train.max_qp_failures:
        row["skipped"] = f"{n_bad} of {J.numel()} rollouts failed (> train.max_qp_failures)"
    elif opt is not None:
        opt.zero_grad(set_to_none=True)
        if est is None:
            L.backward()
        else:
            for k, g in est.grads.items():
                params[k].grad = g
        grads = [p.grad for p in params.values() if p.grad is not None]
        if any(not torch.isfinite(g).all() for g in grads):
            row["skipped"] = "non-finite gradient"
        else:
            row["grad_norm"] = float(torch.sqrt(sum((g ** 2).sum() for g in grads))) if grads else 0.0
            if spec.train.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_(list(params.values()), spec.train.grad_clip)
            for g in opt.param_groups:
                g["lr"] = spec.train.lr * lr_factor(spec, it) * lr_scale
            opt.step()
    return StepResult(row=row, traj=traj, J=J)


class _Batches:
    """The batch of each iteration: a fresh draw from the run's generator (`train.resample`), or
    one fixed batch drawn at the first iteration. The fixed batch is redrawn on resume from the
    generator state it was first drawn from, so a resumed run trains on the same batch."""

    def __init__(self, exp, gen: torch.Generator, n_rollouts: int):
        self.exp, self.gen, self.n_rollouts = exp, gen, n_rollouts
        self.fixed = None
        self.fixed_from: torch.Tensor | None = None  # generator state before the fixed draw

    def _draw(self, T: int, gen: torch.Generator):
        spec = self.exp.spec
        return sample_batch(spec, self.exp.plant, n_plants=spec.train.plants, n_rollouts=self.n_rollouts, T=T,
                            gen=gen, dtype=self.exp.dtype)

    def at(self, T: int):
        if self.exp.spec.train.resample:
            return self._draw(T, self.gen)
        if self.fixed is None:
            self.fixed_from = self.gen.get_state()
            self.fixed = self._draw(T, self.gen)
        return self.fixed

    def state(self) -> dict:
        if self.fixed is None:
            return {}
        return {"fixed_from": self.fixed_from, "fixed_T": int(self.fixed.w.shape[0])}

    def restore(self, st: dict) -> None:
        if st.get("fixed_from") is not None:
            g = torch.Generator().set_state(st["fixed_from"])
            self.fixed_from = st["fixed_from"]
            self.fixed = self._draw(st["fixed_T"], g)


def _resume(run: RunDir, resolved: str, exp, opt, gen: torch.Generator, batches: _Batches) -> tuple[int, float, int]:
    """Load the run's checkpoint into the experiment, optimizer, generator and batches; drop
    metric rows written after it. Returns (start iteration, lr scale, consecutive skips)."""
    if not run.checkpoint.exists():
        raise SpecError(f"--resume {run.path}: no checkpoint.pt in that directory")
    from e2eqp_cli.assemble import load_checkpoint
    from e2eqp_cli.runs import check_resume

    ck = load_checkpoint(run.checkpoint)  # weights_only: a planted pickle cannot run
    run.repair_metrics()  # a line cut by the kill
    check_resume(ck.get("resolved", ""), resolved, run.path)  # only a larger train.iterations may differ
    exp.load_state_dict(ck["model"])
    if opt is not None and ck.get("optimizer"):
        opt.load_state_dict(ck["optimizer"])
    gen.set_state(ck["generator"])
    batches.restore(ck.get("batches", {}))
    start = ck["iteration"]
    rows = run.read_metrics()
    if rows and rows[-1].get("iteration", -1) >= start:  # drop rows after the checkpoint
        keep = [r for r in rows if r.get("iteration", -1) < start]
        atomic_write_text(run.metrics, "".join(json.dumps(r) + "\n" for r in keep))
    return start, ck.get("lr_scale", 1.0), ck.get("consecutive_bad", 0)


def run_training(loaded, out_root: Path, *, resume: Path | None = None, progress=None) -> TrainResult:
    """Train the spec of `loaded` into a new run directory under `out_root` (or continue `resume`)."""
    from e2eqp_cli.assemble import check_buildable
    from e2eqp_cli.config import resolved_yaml
    from e2eqp_cli.logs.mcap import RolloutLog

    progress = progress or (lambda step, metrics: None)
    spec = loaded.spec
    t0 = time.perf_counter()
    exp = check_buildable(loaded)  # memory, every part, the plant's overflow: before the run directory
    params = exp.parameters()
    opt = make_optimizer(spec, params)
    gen = torch.Generator().manual_seed(spec.seed)
    batches = _Batches(exp, gen, rollouts_per_plant(spec))
    start, lr_scale, consecutive_bad = 0, 1.0, 0
    notes: list[str] = []
    resolved = resolved_yaml(spec)
    if resume is not None:
        run = RunDir(Path(resume))
        start, lr_scale, consecutive_bad = _resume(run, resolved, exp, opt, gen, batches)
        notes.append(f"resumed at iteration {start}")
    else:
        run = RunDir.create(out_root, spec.name, loaded.text, resolved, loaded.overrides, loaded=loaded)
        resolved = run.resolved.read_text()  # the referenced files' paths point at the run's copies
    if exp.data_report:
        run.append_metrics({"event": "data", "report": exp.data_report})
    from e2eqp_cli.runs import provenance_metadata

    metadata = {"spec": resolved, **{f"version.{k}": v for k, v in package_versions().items()}, **provenance_metadata()}
    its = spec.train.iterations
    last_loss = math.nan
    mlog = RolloutLog.resume(run.mcap, metadata) if resume is not None else None

    def save_checkpoint(it: int) -> None:
        atomic_torch_save({
            "model": exp.state_dict(), "optimizer": opt.state_dict() if opt else None,
            "generator": gen.get_state(), "iteration": it, "resolved": resolved, "lr_scale": lr_scale,
            "consecutive_bad": consecutive_bad, "batches": batches.state(),
            "params": {k: v.detach().cpu() for k, v in params.items()},
        }, run.checkpoint)

    from e2eqp_cli.logs.sinks import metric_sinks  # metrics.csv, TensorBoard (log.tensorboard)

    progress = metric_sinks(spec, run, exp, progress, iterations=its)
    for it in range(start, its):
        T = horizon_at(spec, it)
        batch = batches.at(T)
        ti = time.perf_counter()
        step = train_step(exp, opt, params, batch, T, it=it, lr_scale=lr_scale, gen=gen)
        row = step.row
        if step.skipped:
            consecutive_bad += 1
            lr_scale *= 0.5
            row["lr_scale"] = lr_scale
            notes.append(f"iteration {it}: step skipped ({step.skipped}); parameters kept, learning rate halved")
            if consecutive_bad >= MAX_CONSECUTIVE_SKIPS:
                run.append_metrics(row)
                save_checkpoint(it)
                raise RunError(f"{spec.name}: training diverged: {MAX_CONSECUTIVE_SKIPS} consecutive iterations skipped (last: {step.skipped}); run directory {run.path}")
        else:
            consecutive_bad = 0
            last_loss = row["loss"]
        row["time_s"] = time.perf_counter() - ti
        if it % spec.train.log_every == 0 or it == its - 1:
            run.append_metrics(row)
        progress(it + 1, row)
        if spec.log.rollouts and step.traj is not None and (it % spec.log.every == 0 or it == its - 1):
            mlog = log_rollouts(exp, step.traj, step.J.detach(), run.mcap, metadata, f"train/it{it}", spec.log.rollouts, mlog)
        if (it + 1) % spec.train.checkpoint_every == 0:
            save_checkpoint(it + 1)
    save_checkpoint(max(its, start))
    if its == 0 or start >= its:
        with torch.no_grad():
            T = spec.objective.horizon
            batch = sample_batch(spec, exp.plant, n_plants=spec.train.plants, n_rollouts=batches.n_rollouts, T=T, gen=gen, dtype=exp.dtype)
            L, J, traj, _ = batch_loss(exp, batch, T)
            last_loss = float(L)
            if spec.log.rollouts and not run.mcap.exists():
                log_rollouts(exp, traj, J, run.mcap, metadata, "train/final", spec.log.rollouts)
    return TrainResult(run_dir=run.path, final_loss=last_loss, wall_s=time.perf_counter() - t0, iterations=its, notes=notes[-5:])


__all__ = ["SMALL_THETA", "StepResult", "TrainResult", "batch_loss", "horizon_at", "log_rollouts", "lr_factor",
           "make_optimizer", "package_versions", "run_training", "train_step"]
