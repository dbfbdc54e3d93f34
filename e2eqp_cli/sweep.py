"""`e2eqp sweep`: one training run per point of a spec's `sweep:` section, in parallel processes
on this machine or, with `--address`, as Ray tasks (the `ray` extra) so that a cluster is an
existing distributed engine's job, not ours.

Points: one parameter (`path` + `values`), every combination of a `grid` over several dotted
paths, or `n` points drawn from `random` distributions (seeded by `sweep.seed`). The summary is
`sweep.json` (one record per point: its parameters, run, final loss), a table, and
`sweep.png` (final loss against each parameter; a heat map for a two-parameter grid)."""

from __future__ import annotations

import json
from pathlib import Path

import yaml

from e2eqp_cli.errors import SpecError


def _point(args: tuple[str, list[str], str, str]) -> dict:
    """Train one sweep point (runs in a worker process or a Ray task)."""
    import torch

    from e2eqp_cli.config import load_spec
    from e2eqp_cli.train import run_training

    spec_path, overrides, out_root, label, *text = args
    torch.set_num_threads(1)  # one point per core: threads would only contend
    torch.set_default_dtype(torch.float64)
    ls = load_spec(spec_path, overrides, text=text[0] if text else None)
    res = run_training(ls, Path(out_root))
    return {"point": label, "run": str(res.run_dir), "final_loss": res.final_loss, "wall_s": res.wall_s}


def _fmt(v) -> str:
    return yaml.safe_dump(v, default_flow_style=True).strip().removesuffix("...").strip()


def _point_gathered(args: tuple) -> dict:
    """A Ray task: train one point into a node-local scratch directory and return the run
    directory as a gzipped tar (bytes), so that the driver writes it into its own `--out`,
    whatever node ran the point. args = (spec path, overrides, out, label[, spec text]): with the
    text (the driver sends the self-contained one, `extends` resolved) no spec file is read on
    the worker's node."""
    import io
    import shutil
    import tarfile
    import tempfile

    spec_path, overrides, _out_root, label, *text = args
    scratch = tempfile.mkdtemp(prefix="e2eqp-point-")
    try:
        res = _point((spec_path, overrides, scratch, label, *text))
        run = Path(res["run"])
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w:gz") as tar:
            tar.add(run, arcname=str(run.relative_to(scratch)))
        try:
            import ray

            node = ray.get_runtime_context().get_node_id()
        except Exception:  # noqa: BLE001 - outside Ray (a direct call): no node id
            node = None
        return {**res, "run": str(run.relative_to(scratch)), "archive": buf.getvalue(), "node": node}
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def gather(result: dict, out_root: Path) -> dict:
    """Unpack a gathered point's run directory into `out_root` (a new name if it exists)."""
    import io
    import tarfile

    rel = Path(result["run"])
    dest = Path(out_root) / rel
    with tarfile.open(fileobj=io.BytesIO(result["archive"]), mode="r:gz") as tar:
        members = tar.getmembers()
        for m in members:  # the archive holds one run directory, nothing outside it
            if Path(m.name).is_absolute() or ".." in Path(m.name).parts or not (m.isfile() or m.isdir()):
                raise SpecError(f"sweep: a gathered run archive has an unexpected member `{m.name}`")
        i = 1
        while dest.exists():
            dest = Path(out_root) / rel.parent / f"{rel.name}-{i}"
            i += 1
        tmp = dest.parent / f".{dest.name}.partial"
        tmp.mkdir(parents=True, exist_ok=True)
        if hasattr(tarfile, "data_filter"):  # Python ≥ 3.10.12 / 3.11.4
            tar.extractall(tmp, members=members, filter="data")
        else:  # older: no filters, but the members were vetted above (plain files and folders inside)
            tar.extractall(tmp, members=members)
        (tmp / rel).rename(dest)
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    out = {k: v for k, v in result.items() if k != "archive"}
    out["run"] = str(dest)
    return out


def sweep_params(sw) -> list[dict[str, object]]:
    """The sweep's points as {dotted path: value}."""
    import itertools

    if sw.path is not None:
        return [{sw.path: v} for v in sw.values]
    if sw.grid is not None:
        keys = list(sw.grid)
        return [dict(zip(keys, combo)) for combo in itertools.product(*(sw.grid[k] for k in keys))]
    import torch

    from e2eqp_cli.sampling import sample_dist

    gen = torch.Generator().manual_seed(int(sw.seed))
    cols = {k: sample_dist(d, sw.n, gen).tolist() for k, d in sw.random.items()}
    return [{k: float(cols[k][i]) for k in cols} for i in range(sw.n)]


def sweep_points(loaded) -> list[tuple[str, list[str]]]:
    sw = loaded.spec.sweep
    if sw is None:
        raise SpecError(f"{loaded.path}: no `sweep:` section (e.g. sweep: {{path: objective.over_plants.beta, values: [0.1, 1, 10]}}, "
                        "or sweep: {grid: {train.lr: [0.01, 0.1], policy.horizon: [5, 10]}})")
    pts = []
    for params in sweep_params(sw):
        sets = [f"{k}={_fmt(v)}" for k, v in params.items()]
        pts.append((", ".join(sets), list(loaded.overrides) + sets + ["sweep=null"]))
    return pts


def summary_figure(results: list[dict], path: Path) -> Path | None:
    """Final loss against each swept parameter (a heat map for a full two-parameter grid)."""
    import math

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    if not results:
        return None
    keys = list(results[0]["params"])
    loss = np.array([r["final_loss"] if r["final_loss"] is not None else math.nan for r in results], dtype=float)

    def numeric(k):
        try:
            return np.array([float(r["params"][k]) for r in results])
        except (TypeError, ValueError):
            return None

    vals = {k: numeric(k) for k in keys}
    if len(keys) == 2 and all(v is not None for v in vals.values()):
        xs, ys = np.unique(vals[keys[0]]), np.unique(vals[keys[1]])
        if len(xs) * len(ys) == len(results) and len(xs) > 1 and len(ys) > 1:
            Z = np.full((len(ys), len(xs)), np.nan)
            for r, L in zip(results, loss):
                Z[np.searchsorted(ys, float(r["params"][keys[1]])), np.searchsorted(xs, float(r["params"][keys[0]]))] = L
            fig, ax = plt.subplots(figsize=(6.4, 4.8))
            im = ax.imshow(Z, origin="lower", aspect="auto", cmap="viridis")
            ax.set_xticks(range(len(xs)), [f"{x:.3g}" for x in xs])
            ax.set_yticks(range(len(ys)), [f"{y:.3g}" for y in ys])
            for i in range(len(ys)):
                for j in range(len(xs)):
                    mid = np.nanmin(Z) + 0.6 * (np.nanmax(Z) - np.nanmin(Z))
                    ax.text(j, i, f"{Z[i, j]:.3g}", ha="center", va="center", fontsize=8, color="k" if Z[i, j] > mid else "w")
            ax.set_xlabel(keys[0])
            ax.set_ylabel(keys[1])
            fig.colorbar(im, ax=ax, label="final training loss L")
            ax.set_title(f"sweep: final loss over the {len(xs)}×{len(ys)} grid", fontsize=9)
            fig.tight_layout()
            fig.savefig(path, dpi=120)
            plt.close(fig)
            return path
    fig, axes = plt.subplots(1, len(keys), figsize=(4.6 * len(keys), 3.8), squeeze=False)
    best = int(np.nanargmin(loss)) if np.isfinite(loss).any() else None
    for ax, k in zip(axes[0], keys):
        x = vals[k]
        if x is None:
            labels = [str(r["params"][k]) for r in results]
            x = np.arange(len(results))
            ax.set_xticks(x, labels, rotation=30, fontsize=7)
        order = np.argsort(x)
        ax.plot(x[order], loss[order], "o-" if len(keys) == 1 else "o", color="C0", ms=4)
        if best is not None:
            ax.plot([x[best]], [loss[best]], "r*", ms=11, label=f"best: L = {loss[best]:.4g}")
            ax.legend(fontsize=7)
        if x.min() > 0 and x.max() / x.min() > 20:
            ax.set_xscale("log")
        ax.set_xlabel(k)
        ax.set_ylabel("final training loss L")
        ax.grid(alpha=0.3)
    fig.suptitle(f"sweep: {len(results)} points", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def run_sweep(loaded, out_root: Path, *, workers: int = 2, address: str | None = None) -> list[str]:
    from e2eqp_cli.config import load_spec

    pts = sweep_points(loaded)
    for _label, ov in pts:  # validate every point before starting any
        load_spec(loaded.path, ov)
    params = sweep_params(loaded.spec.sweep)
    jobs = [(str(loaded.path), ov, str(out_root), label) for label, ov in pts]
    if address is not None:
        from e2eqp_cli.evaluate import ray_connect

        ray_connect(address, workers)
        import ray

        from e2eqp_cli.spec_compose import self_contained_text

        text = self_contained_text(loaded.text, loaded.path)  # the workers read no file of the driver
        remote = ray.remote(_point_gathered)
        refs = [remote.remote((*j, text)) for j in jobs]
        results = []
        for ref in refs:  # one archive in driver memory at a time
            results.append(gather(ray.get(ref), Path(out_root)))
    elif workers <= 1 or len(jobs) == 1:
        results = [_point(j) for j in jobs]
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as ex:
            results = list(ex.map(_point, jobs))
    for r, p in zip(results, params):
        r["params"] = p
    summary = Path(out_root) / loaded.spec.name / "sweep.json"
    summary.parent.mkdir(parents=True, exist_ok=True)
    summary.write_text(json.dumps(results, indent=2))
    fig = summary_figure(results, summary.with_suffix(".png"))
    w = max(len(r["point"]) for r in results)
    lines = [f"{'point':<{w}}  final loss   wall (s)  run"]
    ranked = sorted(range(len(results)), key=lambda i: (results[i]["final_loss"] is None, results[i]["final_loss"]))
    for rank, i in enumerate(ranked):
        r = results[i]
        mark = "  ← best" if rank == 0 else ""
        lines.append(f"{r['point']:<{w}}  {r['final_loss']:<11.6g}  {r['wall_s']:<8.1f}  {r['run']}{mark}")
    return lines + [f"summary: {summary}"] + ([f"figure: {fig}"] if fig else [])
