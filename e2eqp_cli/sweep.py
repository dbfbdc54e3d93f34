"""`e2eqp sweep`: one training run per value of a spec's `sweep:` section, in parallel processes
on this machine or, with `--address`, as Ray tasks (the `ray` extra) so that a cluster is an
existing distributed engine's job, not ours."""

from __future__ import annotations

import json
from pathlib import Path

import yaml

from e2eqp_cli.errors import SpecError


def _point(args: tuple[str, list[str], str, str]) -> dict:
    """Train one sweep point (runs in a worker process or a Ray task)."""
    import torch

    from e2eqp_cli.spec import load_spec
    from e2eqp_cli.train import run_training

    spec_path, overrides, out_root, label = args
    torch.set_num_threads(1)  # one point per core: threads would only contend
    torch.set_default_dtype(torch.float64)
    ls = load_spec(spec_path, overrides)
    res = run_training(ls, Path(out_root))
    return {"point": label, "run": str(res.run_dir), "final_loss": res.final_loss, "wall_s": res.wall_s}


def sweep_points(loaded) -> list[tuple[str, list[str]]]:
    sw = loaded.spec.sweep
    if sw is None:
        raise SpecError(f"{loaded.path}: no `sweep:` section (e.g. sweep: {{path: objective.over_plants.beta, values: [0.1, 1, 10]}})")
    pts = []
    for v in sw.values:
        val = yaml.safe_dump(v, default_flow_style=True).strip().removesuffix("...").strip()
        pts.append((f"{sw.path}={val}", list(loaded.overrides) + [f"{sw.path}={val}", "sweep=null"]))
    return pts


def run_sweep(loaded, out_root: Path, *, workers: int = 2, address: str | None = None) -> list[str]:
    from e2eqp_cli.spec import load_spec

    pts = sweep_points(loaded)
    for _label, ov in pts:  # validate every point before starting any
        load_spec(loaded.path, ov)
    jobs = [(str(loaded.path), ov, str(out_root), label) for label, ov in pts]
    if address is not None:
        try:
            import ray
        except ImportError:
            raise SpecError("--address needs Ray: pip install -e '.[ray]'") from None
        if address == "local":
            ray.init(num_cpus=max(1, workers), include_dashboard=False, ignore_reinit_error=True)
        else:
            ray.init(address=address, ignore_reinit_error=True)
        remote = ray.remote(_point)
        results = ray.get([remote.remote(j) for j in jobs])
    elif workers <= 1 or len(jobs) == 1:
        results = [_point(j) for j in jobs]
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
            results = list(ex.map(_point, jobs))
    summary = Path(out_root) / loaded.spec.name / "sweep.json"
    summary.parent.mkdir(parents=True, exist_ok=True)
    summary.write_text(json.dumps(results, indent=2))
    lines = [f"{r['point']}: final loss {r['final_loss']:.6g} ({r['wall_s']:.1f} s) -> {r['run']}" for r in results]
    return lines + [f"summary: {summary}"]
