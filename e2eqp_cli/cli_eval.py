"""`e2eqp eval`, `analyze`, `compare`, `report`: commands that read trained runs, registered on
`cli.app` (imported by `cli`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from e2eqp_cli.cli import (
    OutOpt,
    SetOpt,
    TrustOpt,
    _edge_defaults,
    _esc,
    _guard,
    _load,
    app,
    err,
    out,
)


@app.command("eval")
@_guard
def eval_(
    target: Annotated[Path, typer.Argument(help="A run directory, or a spec (then its newest run, or the untrained policy).")],
    fleet: Annotated[int | None, typer.Option("--fleet", min=1, help="Fleet size (overrides eval.fleet).")] = None,
    set_: SetOpt = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Seed of the evaluation fleet (overrides eval.seed).")] = None,
    out_dir: OutOpt = Path("runs"),
    untrained: Annotated[bool, typer.Option("--untrained", help="Evaluate the initial policy of the spec (or of the run's spec), not the trained one.")] = False,
    trust_code: TrustOpt = False,
    shard: Annotated[int | None, typer.Option("--shard", min=1, help="Vehicles per seeded shard of the fleet (default 10000; part of the fleet's definition: a fleet of one shard is the single-batch fleet; rounded down to whole plants, at least one, since a plant's rollouts such as a sinusoid bank stay in one shard).")] = None,
    address: Annotated[str | None, typer.Option("--address", help="Ray cluster address (the `ray` extra): the shards run as Ray tasks, the same numbers as here; `local` starts Ray on this machine.")] = None,
    workers: Annotated[int, typer.Option("--workers", min=1, help="CPUs of the Ray instance that `--address local` starts.")] = 2,
) -> None:
    """Evaluate a policy on a fresh seeded fleet; writes eval-<trained|untrained>-fleet<n>-seed<s>.json
    (never overwriting another evaluation) and prints a summary table. The fleet is a sequence of
    seeded shards (--shard vehicles each), one after another here or over Ray workers (--address);
    statistics are computed from the gathered per-vehicle values."""
    from e2eqp_cli.evaluate import run_evaluation

    _edge_defaults()
    overrides = list(set_ or []) + ([f"eval.seed={seed}"] if seed is not None else [])
    if Path(target).is_file():
        _load(target, set_, None, trust_code)  # file checks, run name, user code
    res = run_evaluation(target, out_dir, overrides=overrides, fleet=fleet, untrained=untrained, trust_code=trust_code,
                         shard=shard, address=address, workers=workers)
    _print_eval(res)


def _print_eval(res) -> None:
    from rich.table import Table

    for note in res.notes or []:
        out.print(f"[yellow]note[/]: {_esc(note)}", highlight=False, soft_wrap=True)
    # the title is a line of its own: a table title is wrapped to the table's width (mid-path)
    out.print(_esc(f"eval {res.name}: {res.policy}; fleet {res.summary['fleet']} (seed {res.summary['seed']})"),
              highlight=False, soft_wrap=True)
    t = Table()
    cols = ("mean", "median", "p95", "p99", "max", "min", "std")
    for col in ("metric", "unit", *cols):
        t.add_column(col, justify="right" if col not in ("metric", "unit") else "left", no_wrap=col == "metric")
    units = res.summary.get("units", {})
    for name, st in res.summary["metrics"].items():
        if isinstance(st, dict) and "mean" in st:
            t.add_row(name, units.get(name, ""), *(f"{st[k]:.4g}" if k in st else "—" for k in cols))
    from e2eqp_cli.compare import print_table

    print_table(out, t)
    n, fl = res.summary.get("diverged_rollouts", 0), res.summary["fleet"]
    if n or res.summary.get("failed_rollouts", 0):
        err.print(f"[yellow]warning[/]: {n} of {fl} rollouts diverged and {res.summary.get('failed_rollouts', 0)} failed "
                  "(QP failure or non-finite state); their values are in the statistics above (see the `diverged` "
                  "column of the per-vehicle CSV)", highlight=False, soft_wrap=True)
    for k, v in res.summary.get("experiment", {}).items():
        out.print(f"  {_esc(k)}: {_esc(v)}", highlight=False, soft_wrap=True)
    out.print(f"written: {_esc(res.path)}", highlight=False, soft_wrap=True)


@app.command()
@_guard
def analyze(
    target: Annotated[Path, typer.Argument(help="A run directory, or a spec (then its newest run).")],
    out_dir: OutOpt = Path("runs"),
) -> None:
    """Learned parameters in readable form; for a linear law: K_θ, eigenvalues, H2/H∞ norms next to the baselines (analysis.json)."""
    from e2eqp_cli.analyze import analyze_run, render, resolve_run

    _edge_defaults()
    render(analyze_run(resolve_run(target, out_dir)), out)


@app.command()
@_guard
def compare(
    targets: Annotated[list[Path], typer.Argument(help="Run directories (their eval.json) or eval JSON files of `e2eqp eval`.")],
    label: Annotated[list[str] | None, typer.Option("--label", help="Name of each evaluation in the table and figure (one per target, in order).")] = None,
    metric: Annotated[str | None, typer.Option("--metric", help="Metric of the CDF figure (default: landing_error, rms_error, final_angle_error or J).")] = None,
    figure: Annotated[Path, typer.Option("--figure", help="Where to write the CDF figure (PNG); compare.json goes beside it.")] = Path("compare.png"),
) -> None:
    """One table (each metric's mean, median, p95, p99, max, min, std, unit) and one CDF figure of the main metric per policy."""
    from e2eqp_cli import compare as cmp_mod

    res = cmp_mod.compare(targets, label, metric)
    cmp_mod.render(res, out)
    fig = cmp_mod.cdf_figure(res, figure)
    js = cmp_mod.write_json(res, figure.with_suffix(".json"))
    out.print(f"wrote {fig}\nwrote {js}", highlight=False)


@app.command()
@_guard
def report(
    target: Annotated[Path, typer.Argument(help="A run directory, or a spec (then its newest run).")],
    out_dir: OutOpt = Path("runs"),
) -> None:
    """Plot the training curve and sample trajectories into the run's figures/ (PNG)."""
    from e2eqp_cli.report import make_report
    from e2eqp_cli.runs import RunDir, run_user_code

    _edge_defaults()
    if Path(target).is_dir():
        code = run_user_code(RunDir(Path(target)))
        if code is not None:
            out.print(f"[yellow]note[/]: executes user code {_esc(code)} (the run's copy, sha256 checked)", highlight=False, soft_wrap=True)
    else:
        _load(target, None, None, trust_code=True)  # file checks; the user code that runs is the run's copy
    files = make_report(target, out_dir)
    for f in files:
        out.print(f"wrote {_esc(f)}", highlight=False)
