"""`e2eqp report`: the training curve and sample trajectories of a run, as PNGs in figures/."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from e2eqp_cli.errors import SpecError
from e2eqp_cli.runs import RunDir, resolve_target, runs_of


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def training_curve(run: RunDir) -> Path:
    plt = _plt()
    rows = [r for r in run.read_metrics() if "iteration" in r]
    if not rows:
        raise SpecError(f"{run.path}: metrics.jsonl has no iterations yet")
    it = np.array([r["iteration"] for r in rows])
    loss = np.array([r["loss"] for r in rows], dtype=float)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(it, loss, lw=1.5, label="L = ρ_p(ρ_w(J))")
    if all(r.get("J_mean") is not None for r in rows):
        ax.plot(it, [r["J_mean"] for r in rows], lw=1, alpha=0.6, label="mean J")
    skipped = [r["iteration"] for r in rows if r.get("skipped")]
    if skipped:
        ax.plot(skipped, np.interp(skipped, it, loss), "rx", label="skipped step")
    if np.all(loss[np.isfinite(loss)] > 0) and np.nanmax(loss) / max(np.nanmin(loss), 1e-300) > 20:
        ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    run.figures.mkdir(exist_ok=True)
    path = run.figures / "training_curve.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def trajectories(run: RunDir, n: int = 4) -> Path | None:
    """Sample closed-loop trajectories of the trained policy (fresh seeded batch)."""

    from e2eqp_cli.evaluate import evaluate_experiment
    from e2eqp_cli.experiment import build_experiment
    from e2eqp_cli.spec import load_spec

    plt = _plt()
    ls = load_spec(run.resolved)
    exp = build_experiment(ls)
    if run.checkpoint.exists():
        from e2eqp_cli.runs import load_checkpoint

        exp.load_state_dict(load_checkpoint(run.checkpoint)["model"])  # weights_only: no pickle runs
    traj, _, _ = evaluate_experiment(exp, fleet=n, seed=ls.spec.eval.seed)
    x = traj.x.cpu().numpy()
    u = traj.u.cpu().numpy()
    t = np.arange(x.shape[0]) * exp.plant.dt
    nx, nu = x.shape[2], u.shape[2]
    fig, axes = plt.subplots(nx + nu, 1, figsize=(7, 1.6 * (nx + nu)), sharex=True)
    axes = np.atleast_1d(axes)
    for i in range(nx):
        axes[i].plot(t, x[:, :n, i], lw=1)
        axes[i].set_ylabel(exp.plant.state_names[i])
    for j in range(nu):
        axes[nx + j].step(t[:-1], u[:, :n, j], where="post", lw=1)
        axes[nx + j].set_ylabel(exp.plant.input_names[j])
    axes[-1].set_xlabel("time (s)")
    for a in axes:
        a.grid(alpha=0.3)
    fig.suptitle(f"{ls.spec.name}: {min(n, x.shape[1])} closed-loop rollouts")
    fig.tight_layout()
    path = run.figures / "trajectories.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def make_report(target: Path, out_root: Path) -> list[Path]:
    from e2eqp_cli.spec import load_spec

    run_dir, spec_path = resolve_target(Path(target), Path(out_root))
    if run_dir is None:
        name = load_spec(spec_path).spec.name
        runs = runs_of(out_root, name)
        if not runs:
            raise SpecError(f"{target}: no runs of `{name}` under {out_root}; train it first (e2eqp train {target})")
        run_dir = runs[-1]
    run = RunDir(run_dir)
    files = [training_curve(run)]
    p = trajectories(run)
    if p is not None:
        files.append(p)
    return files
