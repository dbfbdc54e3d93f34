"""The `e2eqp` command line. Only this module turns exceptions into messages and exit codes:
0 success, 1 a run that failed, 2 bad input (spec, path, option)."""

from __future__ import annotations

import functools
import os
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from e2eqp_cli.errors import E2EQPError, RunError, SpecError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    rich_markup_mode="rich",
    help="Train and evaluate end-to-end QP-based policies from YAML specs.",
    pretty_exceptions_enable=False,
)
out = Console()
err = Console(stderr=True)

SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", "-s", help="Override a spec field: dotted.path=value (repeatable), e.g. --set train.iterations=5"),
]
SeedOpt = Annotated[int | None, typer.Option("--seed", help="Override the spec's seed.")]
OutOpt = Annotated[Path, typer.Option("--out", help="Directory that holds the runs.")]


def _guard(fn):
    """Run a command body; map our exceptions to one clear paragraph and an exit code."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except SpecError as exc:
            err.print(f"[bold red]error:[/] {exc}", markup=True, highlight=False, soft_wrap=True)
            raise typer.Exit(2) from None
        except RunError as exc:
            err.print(f"[bold red]run failed:[/] {exc}", highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
        except E2EQPError as exc:
            err.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            err.print("[yellow]interrupted[/]: everything written so far is kept.")
            raise typer.Exit(130) from None
        except Exception as exc:  # noqa: BLE001 - the user sees one line, developers opt in to the trace
            if os.environ.get("E2EQP_DEBUG"):
                raise
            err.print(
                f"[bold red]internal error:[/] {type(exc).__name__}: {exc}\n"
                "This is a bug in e2eqp; rerun with E2EQP_DEBUG=1 for the traceback.",
                highlight=False,
                soft_wrap=True,
            )
            raise typer.Exit(1) from None

    return wrapper


def _overrides(set_: list[str] | None, seed: int | None) -> list[str]:
    items = list(set_ or [])
    if seed is not None:
        items.append(f"seed={seed}")
    return items


def _load(spec: Path, set_: list[str] | None, seed: int | None):
    from e2eqp_cli.spec import load_spec

    return load_spec(spec, _overrides(set_, seed))


def _edge_defaults() -> None:
    """Global torch state is set here, at the edge, never on import. One intra-op thread by
    default: the batched QPs here are small, and a second thread that contends with another
    process for a core slowed training ~8x on a 2-core machine (E2EQP_THREADS overrides)."""
    import torch

    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(max(1, int(os.environ.get("E2EQP_THREADS", "1"))))


def _summary(ls) -> str:
    s = ls.spec
    pol = s.policy
    extra = ""
    if getattr(pol, "horizon", None) is not None:
        extra = f" (N={pol.horizon})"
    elif getattr(pol, "hidden", None) is not None:
        extra = f" ({pol.hidden} hidden)"
    rand = f", randomizes {', '.join(s.plant.randomize)}" if s.plant.randomize else ""
    return (
        f"{s.name}: plant {s.plant.kind}{rand}; policy {pol.structure}{extra}; estimator {s.estimator.kind}; "
        f"disturbance {s.disturbance.kind}; T={s.objective.horizon}; "
        f"ρ_w={s.objective.over_disturbances.kind}, ρ_p={s.objective.over_plants.kind}; "
        f"{s.train.iterations} iterations × {s.train.plants}×{s.train.rollouts} rollouts"
    )


@app.command()
@_guard
def validate(
    specs: Annotated[list[Path] | None, typer.Argument(help="Spec files to check.")] = None,
    set_: SetOpt = None,
    seed: SeedOpt = None,
    explain: Annotated[bool, typer.Option("--explain", help="Print every spec field with its description.")] = False,
) -> None:
    """Check specs; print a one-line summary of each (exit 2 if any is invalid)."""
    from e2eqp_cli.spec import load_spec

    if explain:
        from e2eqp_cli.spec.explain import explain_schema

        out.print(explain_schema(), highlight=False, markup=False)
        if not specs:
            return
    if not specs:
        raise SpecError("validate: give at least one spec file (or --explain)")
    bad = 0
    for path in specs:
        try:
            from e2eqp_cli.experiment import check_buildable, check_sweep

            _edge_defaults()
            ls = load_spec(path, _overrides(set_, seed))
            check_buildable(ls)  # validate means "will train": everything train builds, no rollout
            check_sweep(ls)
        except SpecError as exc:
            bad += 1
            err.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
            continue
        out.print(f"[green]ok[/] {path}: {_summary(ls)}", highlight=False, soft_wrap=True)
        from e2eqp_cli.spec_compose import extends_chain

        chain = extends_chain(path)
        if chain:
            rel = [os.path.relpath(c) if not os.path.relpath(c).startswith("../..") else str(c) for c in chain]
            out.print(f"   extends {' -> '.join(rel)} (merged; `e2eqp show` prints the result)", highlight=False, soft_wrap=True)
    if bad:
        raise typer.Exit(2)


@app.command()
@_guard
def show(
    spec: Annotated[Path, typer.Argument(help="Spec file.")],
    set_: SetOpt = None,
    seed: SeedOpt = None,
) -> None:
    """Print the resolved spec (defaults filled in) and the policy's QP: sizes, dependencies, math."""
    from e2eqp_cli.spec import resolved_yaml

    ls = _load(spec, set_, seed)
    out.rule(f"[bold]{ls.spec.name}[/] — resolved spec")
    out.print(resolved_yaml(ls.spec), highlight=False, markup=False)
    from e2eqp_cli.experiment import build_experiment

    exp = build_experiment(ls)
    out.rule("policy QP")
    out.print(exp.policy.describe(), highlight=False, markup=False)


@app.command()
@_guard
def train(
    spec: Annotated[Path, typer.Argument(help="Spec file.")],
    set_: SetOpt = None,
    seed: SeedOpt = None,
    out_dir: OutOpt = Path("runs"),
    resume: Annotated[Path | None, typer.Option("--resume", help="Run directory to continue from its checkpoint.")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress bar.")] = False,
) -> None:
    """Train the spec's policy; writes a run directory (spec, metrics, checkpoint, MCAP)."""
    from e2eqp_cli.train import run_training

    _edge_defaults()
    ls = _load(spec, set_, seed)
    with _progress(quiet, ls.spec.train.iterations, f"training {ls.spec.name}") as progress:
        result = run_training(ls, out_dir, resume=resume, progress=progress)
    out.print(f"[green]done[/]: {result.run_dir}  (final loss {result.final_loss:.6g}, {result.wall_s:.1f} s)", highlight=False)
    for line in result.notes:
        out.print(f"[yellow]note[/]: {line}", highlight=False)


@app.command("eval")
@_guard
def eval_(
    target: Annotated[Path, typer.Argument(help="A run directory, or a spec (then its newest run, or the untrained policy).")],
    fleet: Annotated[int | None, typer.Option("--fleet", min=1, help="Fleet size (overrides eval.fleet).")] = None,
    set_: SetOpt = None,
    seed: SeedOpt = None,
    out_dir: OutOpt = Path("runs"),
    untrained: Annotated[bool, typer.Option("--untrained", help="Evaluate the spec's initial policy even if runs exist.")] = False,
) -> None:
    """Evaluate a policy on a fresh seeded fleet; writes eval.json and prints a summary table."""
    from e2eqp_cli.evaluate import run_evaluation

    _edge_defaults()
    res = run_evaluation(target, out_dir, overrides=_overrides(set_, seed), fleet=fleet, untrained=untrained)
    _print_eval(res)


def _print_eval(res) -> None:
    from rich.table import Table

    t = Table(title=f"eval {res.name}: fleet {res.summary['fleet']} (seed {res.summary['seed']})")
    cols = ("mean", "median", "p95", "p99", "max", "min", "std")
    for col in ("metric", "unit", *cols):
        t.add_column(col, justify="right" if col not in ("metric", "unit") else "left", no_wrap=col == "metric")
    units = res.summary.get("units", {})
    for name, st in res.summary["metrics"].items():
        if isinstance(st, dict) and "mean" in st:
            t.add_row(name, units.get(name, ""), *(f"{st[k]:.4g}" if k in st else "—" for k in cols))
    out.print(t)
    n, fl = res.summary.get("diverged_rollouts", 0), res.summary["fleet"]
    if n or res.summary.get("failed_rollouts", 0):
        err.print(f"[yellow]warning[/]: {n} of {fl} rollouts diverged and {res.summary.get('failed_rollouts', 0)} failed "
                  "(QP failure or non-finite state); their values are in the statistics above (see the `diverged` "
                  "column of the per-vehicle CSV)", highlight=False, soft_wrap=True)
    for k, v in res.summary.get("experiment", {}).items():
        out.print(f"  {k}: {v}", highlight=False)
    out.print(f"written: {res.path}", highlight=False)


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

    _edge_defaults()
    files = make_report(target, out_dir)
    for f in files:
        out.print(f"wrote {f}", highlight=False)


@app.command()
@_guard
def sweep(
    spec: Annotated[Path, typer.Argument(help="Spec with a `sweep:` section.")],
    set_: SetOpt = None,
    seed: SeedOpt = None,
    out_dir: OutOpt = Path("runs"),
    workers: Annotated[int, typer.Option("--workers", min=1, help="Parallel processes.")] = 2,
    address: Annotated[str | None, typer.Option("--address", help="Ray cluster address (needs the `ray` extra); `local` for Ray local mode.")] = None,
) -> None:
    """Train one run per value of the spec's sweep (parallel processes, or Ray tasks)."""
    from e2eqp_cli.sweep import run_sweep

    _edge_defaults()
    ls = _load(spec, set_, seed)
    for line in run_sweep(ls, out_dir, workers=workers, address=address):
        out.print(line, highlight=False)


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
    out.print(f"[green]report[/]: {path}", highlight=False)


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


class _progress:
    """A rich progress bar fed by the trainer's `progress(step, metrics)` callback."""

    def __init__(self, quiet: bool, total: int, title: str):
        self.quiet = quiet or not sys.stderr.isatty()
        self.total = total
        self.title = title

    def __enter__(self):
        if self.quiet:
            return lambda step, metrics: None
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        self._p = Progress(
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            TextColumn("loss {task.fields[loss]}"), console=err, transient=False,
        )
        self._p.start()
        task = self._p.add_task(self.title, total=self.total, loss="—")

        def cb(step: int, metrics: dict) -> None:
            loss = metrics.get("loss")
            self._p.update(task, completed=step, loss=f"{loss:.5g}" if isinstance(loss, float) else "—")

        return cb

    def __exit__(self, *exc):
        if not self.quiet:
            self._p.stop()
        return False


def main() -> None:
    app()


if __name__ == "__main__":
    main()
