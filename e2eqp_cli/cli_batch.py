"""`e2eqp sweep`, `reproduce`, `export`: commands over many runs or toward deployment, registered
on `cli.app` (imported by `cli`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from e2eqp_cli.cli import (
    OutOpt,
    SeedOpt,
    SetOpt,
    TrustOpt,
    _edge_defaults,
    _esc,
    _guard,
    _load,
    app,
    out,
)


@app.command()
@_guard
def sweep(
    spec: Annotated[Path, typer.Argument(help="Spec with a `sweep:` section.")],
    set_: SetOpt = None,
    seed: SeedOpt = None,
    out_dir: OutOpt = Path("runs"),
    workers: Annotated[int, typer.Option("--workers", min=1, help="Parallel processes.")] = 2,
    address: Annotated[str | None, typer.Option("--address", help="Ray cluster address (needs the `ray` extra); `local` for Ray local mode.")] = None,
    trust_code: TrustOpt = False,
) -> None:
    """Train one run per value of the spec's sweep (parallel processes, or Ray tasks)."""
    from e2eqp_cli.sweep import run_sweep

    _edge_defaults()
    ls = _load(spec, set_, seed, trust_code)
    for line in run_sweep(ls, out_dir, workers=workers, address=address):
        out.print(_esc(line), highlight=False)


@app.command()
@_guard
def reproduce(
    quick: Annotated[bool, typer.Option("--quick", help="Reduced budget: every experiment end to end in minutes.")] = False,
    only: Annotated[list[str] | None, typer.Option("--only", help="Run only these experiments (repeatable).")] = None,
    out_dir: Annotated[Path, typer.Option("--out", help="Output directory (REPORT.md, runs, figures).")] = Path("reproduce"),
    force: Annotated[bool, typer.Option("--force", help="Redo every stage, even if cached.")] = False,
) -> None:
    """Train and evaluate every paper experiment and write REPORT.md with figures and a claims table."""
    from e2eqp_cli.reproduce import run_reproduce

    _edge_defaults()
    path = run_reproduce(out_dir, quick=quick, only=only, force=force, console=out)
    out.print(f"[green]report[/]: {_esc(path)}", highlight=False, soft_wrap=True)
    from e2eqp_cli.reproduce import crashed_experiments

    crashed = crashed_experiments(out_dir)
    if crashed:
        from e2eqp_cli.errors import RunError

        raise RunError(f"{len(crashed)} experiment{'s' if len(crashed) != 1 else ''} crashed: {', '.join(crashed)} "
                       f"(see {path}; E2EQP_DEBUG=1 for the traceback)")


@app.command("export")
@_guard
def export_(
    run: Annotated[Path, typer.Argument(help="A run directory (with checkpoint.pt).")],
    to: Annotated[str, typer.Option("--to", help="Target: json, npz (the policy as data), c (C99 library), onnx (projection/mlp).")],
    out_dir: Annotated[Path, typer.Option("--out", help="Directory to write the export and check.json into.")],
    check_obs: Annotated[int, typer.Option("--check-obs", help="Seeded observations the export is checked on against torch.")] = 10000,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the check observations.")] = 0,
    name: Annotated[str, typer.Option("--name", help="C: prefix of the files and functions (<name>_policy.h, <name>_step).")] = "e2eqp",
    no_check: Annotated[bool, typer.Option("--no-check", help="Write the export only (check.json then lists the files).")] = False,
) -> None:
    """Export a trained policy (and its estimator) out of Python; writes check.json (max |Δu| vs torch)."""
    from e2eqp_cli.export import export_run

    _edge_defaults()
    rep = export_run(run, to, out_dir, n_check=check_obs, seed=seed, prefix=name, check=not no_check)
    out.print(f"[green]exported[/] {rep['spec']} ({rep['structure']}, estimator {rep['estimator']}) to {out_dir}: "
              f"{', '.join(rep['files'])}", highlight=False)
    for k, v in rep.items():
        if isinstance(v, dict) and "max_abs_du" in v and "n" in v:
            t = v.get("us_per_call")
            extra = f", median {t['median']:.2f} µs, max {t['max']:.1f} µs per call" if t else ""
            out.print(f"  {k}: max |Δu| {v['max_abs_du']:.3g} (relative {v['max_rel_du']:.3g}) on {v['n']} observations{extra}", highlight=False)
    out.print(f"written: {Path(out_dir) / 'check.json'}", highlight=False)
