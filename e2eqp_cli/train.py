"""The optimization loop: sample a batch, roll out, L = ρ_p(ρ_w(J)), backward, step.

The trainer never prints: it calls `progress(step, metrics)`. It writes the run directory as it
goes (metrics per iteration, periodic checkpoints, MCAP of a few rollouts), so an interrupted run
keeps everything it had written and `--resume RUN` continues from the last checkpoint.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from e2eqp_cli.errors import RunError, SpecError
from e2eqp_cli.runs import RunDir, atomic_torch_save
from e2eqp_cli.sampling import rollouts_per_plant, sample_batch

#: θ with at most this many entries is written into every metrics row (`params`), so that the
#: history of a small policy (e.g. an MPC's Q, R, P) can be replayed after training.
SMALL_THETA = 64


@dataclass
class TrainResult:
    run_dir: Path
    final_loss: float
    wall_s: float
    iterations: int
    notes: list[str] = field(default_factory=list)


def package_versions() -> dict[str, str]:
    import importlib.metadata as md

    out = {}
    for pkg in ("e2eqp-cli", "torch", "numpy", "cvxpy", "clarabel", "control", "scipy", "mcap"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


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


def batch_loss(exp, batch, T: int):
    """Roll out and reduce: returns (L, J (B,), traj, n_failed)."""
    from e2eqp_cli.risk import nested
    from e2eqp_cli.rollout import finite_or_masked, rollout

    traj = rollout(exp.plant, exp.policy, exp.estimator, batch, T)
    J = exp.loss(traj)
    Jm, n_bad = finite_or_masked(J, traj.failed)
    L = nested(Jm.reshape(batch.n_plants, batch.n_rollouts), exp.spec.objective.over_disturbances, exp.spec.objective.over_plants)
    return L, J, traj, n_bad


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


def log_rollouts(exp, traj, J, path: Path, metadata: dict, label: str, n: int, log: object | None = None):
    """Append the first n rollouts of a trajectory to the MCAP log (rewritten atomically)."""
    from e2eqp_cli.logs.mcap import RolloutLog

    if log is None:
        log = RolloutLog(path, metadata)
    plant = exp.plant
    sig = exp.spec.log.signals
    n = min(n, traj.x.shape[1])
    for i in range(n):
        s = {}
        if "state" in sig:
            s["state"] = (list(plant.state_names), traj.x[:, i].detach().cpu().numpy())
        if "input" in sig:
            s["input"] = (list(plant.input_names), traj.u[:, i].detach().cpu().numpy())
        if "disturbance" in sig and plant.nw:
            s["disturbance"] = (list(plant.disturbance_names), traj.w[:, i].detach().cpu().numpy())
        if "qp" in sig:
            import numpy as np

            s["qp"] = (["iterations", "status"], np.stack([traj.qp_iters[:, i].cpu().numpy(), traj.qp_status[:, i].cpu().numpy()], 1))
        pose = None
        if "pose" in sig and hasattr(plant, "pose"):
            pose = plant.pose(traj.x[:, i].detach()).cpu().numpy()
        log.add(i, plant.dt, s, loss=float(J[i]) if "loss" in sig else None, pose=pose, label=label)
    log.flush()
    return log


def run_training(loaded, out_root: Path, *, resume: Path | None = None, progress=None) -> TrainResult:
    from e2eqp_cli.experiment import build_experiment
    from e2eqp_cli.spec import resolved_yaml

    progress = progress or (lambda step, metrics: None)
    spec = loaded.spec
    t0 = time.perf_counter()
    exp = build_experiment(loaded)
    dtype = exp.dtype
    params = exp.parameters()
    opt = make_optimizer(spec, params)
    gen = torch.Generator().manual_seed(spec.seed)
    start = 0
    notes: list[str] = []
    lr_scale = 1.0
    resolved = resolved_yaml(spec)
    if resume is not None:
        run = RunDir(Path(resume))
        if not run.checkpoint.exists():
            raise SpecError(f"--resume {resume}: no checkpoint.pt in that directory")
        from e2eqp_cli.runs import check_resume, load_checkpoint

        ck = load_checkpoint(run.checkpoint)  # weights_only: a planted pickle cannot run
        run.repair_metrics()  # a line cut by the kill
        check_resume(ck.get("resolved", ""), resolved, resume)  # only a larger train.iterations may differ
        exp.load_state_dict(ck["model"])
        if opt is not None and ck.get("optimizer"):
            opt.load_state_dict(ck["optimizer"])
        gen.set_state(ck["generator"])
        start = ck["iteration"]
        lr_scale = ck.get("lr_scale", 1.0)
        notes.append(f"resumed at iteration {start}")
        rows = run.read_metrics()
        if rows and rows[-1].get("iteration", -1) >= start:  # drop rows after the checkpoint
            import json

            from e2eqp_cli.runs import atomic_write_text

            keep = [r for r in rows if r.get("iteration", -1) < start]
            atomic_write_text(run.metrics, "".join(json.dumps(r) + "\n" for r in keep))
    else:
        run = RunDir.create(out_root, spec.name, loaded.text, resolved, loaded.overrides, loaded=loaded)
    if exp.data_report:
        run.append_metrics({"event": "data", "report": exp.data_report})
    from e2eqp_cli.runs import provenance_metadata

    metadata = {"spec": resolved, **{f"version.{k}": v for k, v in package_versions().items()}, **provenance_metadata()}
    n_roll = rollouts_per_plant(spec)
    its = spec.train.iterations
    last_loss = math.nan
    consecutive_bad = 0
    from e2eqp_cli.logs.mcap import RolloutLog

    mlog = RolloutLog.resume(run.mcap, metadata) if resume is not None else None

    def save_checkpoint(it: int) -> None:
        atomic_torch_save({
            "model": exp.state_dict(), "optimizer": opt.state_dict() if opt else None,
            "generator": gen.get_state(), "iteration": it, "resolved": resolved, "lr_scale": lr_scale,
            "params": {k: v.detach().cpu() for k, v in params.items()},
        }, run.checkpoint)

    fixed_batch = None
    small_theta = 0 < sum(p.numel() for p in params.values()) <= SMALL_THETA
    for it in range(start, its):
        T = horizon_at(spec, it)
        if spec.train.resample or fixed_batch is None:
            batch = sample_batch(spec, exp.plant, n_plants=spec.train.plants, n_rollouts=n_roll, T=T, gen=gen, dtype=dtype)
            fixed_batch = batch
        else:
            batch = fixed_batch
        ti = time.perf_counter()
        L, J, traj, n_bad = batch_loss(exp, batch, T)
        frac_bad = n_bad / J.numel()
        row = {"iteration": it, "loss": float(L.detach()), "T": T, "qp_failures": traj.qp_failures,
               "failed_rollouts": n_bad, "J_mean": float(J.detach()[torch.isfinite(J.detach())].mean()) if torch.isfinite(J.detach()).any() else None,
               "J_max": float(J.detach()[torch.isfinite(J.detach())].max()) if torch.isfinite(J.detach()).any() else None}
        if small_theta:  # θ at which this row's loss was evaluated (before the step), for gain histories
            row["params"] = {k: v.detach().cpu().reshape(-1).tolist() for k, v in params.items()}
        skipped = None
        if not torch.isfinite(L):
            skipped = "non-finite loss"
        elif frac_bad > spec.train.max_qp_failures:
            skipped = f"{n_bad} of {J.numel()} rollouts failed (> train.max_qp_failures)"
        elif opt is not None:
            opt.zero_grad(set_to_none=True)
            L.backward()
            grads = [p.grad for p in params.values() if p.grad is not None]
            if any(not torch.isfinite(g).all() for g in grads):
                skipped = "non-finite gradient"
            else:
                gnorm = torch.sqrt(sum((g ** 2).sum() for g in grads)) if grads else torch.tensor(0.0)
                row["grad_norm"] = float(gnorm)
                if spec.train.grad_clip is not None:
                    torch.nn.utils.clip_grad_norm_(list(params.values()), spec.train.grad_clip)
                for g in opt.param_groups:
                    g["lr"] = spec.train.lr * lr_factor(spec, it) * lr_scale
                opt.step()
        if skipped:
            consecutive_bad += 1
            lr_scale *= 0.5
            row["skipped"] = skipped
            row["lr_scale"] = lr_scale
            notes.append(f"iteration {it}: step skipped ({skipped}); parameters kept, learning rate halved")
            if consecutive_bad >= 10:
                run.append_metrics(row)
                save_checkpoint(it)
                raise RunError(f"{spec.name}: training diverged: 10 consecutive iterations skipped (last: {skipped}); run directory {run.path}")
        else:
            consecutive_bad = 0
            last_loss = row["loss"]
        row["time_s"] = time.perf_counter() - ti
        if it % spec.train.log_every == 0 or it == its - 1:
            run.append_metrics(row)
        progress(it + 1, row)
        if spec.log.rollouts and (it % spec.log.every == 0 or it == its - 1):
            mlog = log_rollouts(exp, traj, J.detach(), run.mcap, metadata, f"train/it{it}", spec.log.rollouts, mlog)
        if (it + 1) % spec.train.checkpoint_every == 0:
            save_checkpoint(it + 1)
    save_checkpoint(max(its, start))
    if its == 0 or start >= its:
        with torch.no_grad():
            T = spec.objective.horizon
            batch = sample_batch(spec, exp.plant, n_plants=spec.train.plants, n_rollouts=n_roll, T=T, gen=gen, dtype=dtype)
            L, J, traj, _ = batch_loss(exp, batch, T)
            last_loss = float(L)
            if spec.log.rollouts and not run.mcap.exists():
                log_rollouts(exp, traj, J, run.mcap, metadata, "train/final", spec.log.rollouts)
    return TrainResult(run_dir=run.path, final_loss=last_loss, wall_s=time.perf_counter() - t0, iterations=its, notes=notes[-5:])
