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
# soft_wrap: a line longer than the console (80 columns when not a terminal) is never broken in
# the middle of a value or a path
out = Console(soft_wrap=True)
err = Console(stderr=True, soft_wrap=True)

SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", "-s", help="Override a spec field: dotted.path=value (repeatable), e.g. --set train.iterations=5"),
]
SeedOpt = Annotated[int | None, typer.Option("--seed", help="Override the spec's seed.")]
OutOpt = Annotated[Path, typer.Option("--out", help="Directory that holds the runs.")]
TrustOpt = Annotated[bool, typer.Option("--trust-code", help="Run a spec's user Python (cvxpy `problem:`) even from outside the spec's folder.")]


def _version(value: bool) -> None:
    if value:
        from e2eqp_cli.runs import package_version

        out.print(f"e2eqp {package_version()}", highlight=False)
        raise typer.Exit(0)


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")] = False,
) -> None:
    """Train and evaluate end-to-end QP-based policies from YAML specs."""


def _esc(x) -> str:
    """A message as literal text: brackets in it (`[state, smell]`, `uniform[0]`) are not markup."""
    from rich.markup import escape

    return escape(str(x))


def _guard(fn):
    """Run a command body; map our exceptions to one clear paragraph and an exit code."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except typer.Exit:
            raise
        except SpecError as exc:
            err.print(f"[bold red]error:[/] {_esc(exc)}", markup=True, highlight=False, soft_wrap=True)
            raise typer.Exit(2) from None
        except RunError as exc:
            err.print(f"[bold red]run failed:[/] {_esc(exc)}", highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
        except E2EQPError as exc:
            err.print(f"[bold red]error:[/] {_esc(exc)}", highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            err.print("[yellow]interrupted[/]: everything written so far is kept.")
            raise typer.Exit(130) from None
        except OSError as exc:  # the environment, not a bug: a full disk, a read-only folder, a lost file
            if os.environ.get("E2EQP_DEBUG"):
                raise
            where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
            err.print(f"[bold red]error:[/] {_esc(exc.strerror or exc)}{_esc(where)}", highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
        except Exception as exc:  # noqa: BLE001 - the user sees one line, developers opt in to the trace
            if os.environ.get("E2EQP_DEBUG"):
                raise
            err.print(
                f"[bold red]internal error:[/] {type(exc).__name__}: {_esc(exc)}\n"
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


def _load(spec: Path, set_: list[str] | None, seed: int | None, trust_code: bool = False):
    """Read (a small UTF-8 regular file, checked before reading), override and validate a spec;
    refuse a run name that would leave --out and user code from outside the spec's folder."""
    from e2eqp_cli.config import load_spec
    from e2eqp_cli.runs import check_user_code, read_spec_file, runs_base

    ls = load_spec(spec, _overrides(set_, seed), text=read_spec_file(spec))
    runs_base(Path("."), ls.spec.name, ls)
    check_user_code(ls, trust_code)
    return ls


def _threads() -> int:
    raw = os.environ.get("E2EQP_THREADS", "1")
    try:
        n = int(raw)
    except ValueError:
        n = 0
    if n < 1 or n > 4096:
        raise SpecError(f"E2EQP_THREADS={raw!r}: expected a positive integer (torch intra-op threads), e.g. E2EQP_THREADS=2")
    return n


def _edge_defaults() -> None:
    """Global torch state is set here, at the edge, never on import. One intra-op thread by
    default: the batched QPs here are small, and a second thread that contends with another
    process for a core slowed training ~8x on a 2-core machine (E2EQP_THREADS overrides)."""
    n = _threads()
    import torch

    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(n)


def _summary(ls) -> str:
    s = ls.spec
    pol = s.policy
    extra = ""
    if getattr(pol, "horizon", None) is not None:
        extra = f" (N={pol.horizon})"
    elif getattr(pol, "hidden", None) is not None:
        extra = f" ({pol.hidden} hidden)"
    rand = f", randomizes {', '.join(s.plant.randomize)}" if s.plant.randomize else ""
    from e2eqp_cli.sampling import rollouts_per_plant

    n_roll = rollouts_per_plant(s)
    return (
        f"{s.name}: plant {s.plant.kind}{rand}; policy {pol.structure}{extra}; estimator {s.estimator.kind}; "
        f"disturbance {s.disturbance.kind}; T={s.objective.horizon}; "
        f"ρ_w={s.objective.over_disturbances.kind}, ρ_p={s.objective.over_plants.kind}; "
        f"{s.train.iterations} iterations × {s.train.plants * n_roll} rollouts ({s.train.plants} plant"
        f"{'s' if s.train.plants != 1 else ''} × {n_roll}"
        f"{' frequencies' if s.disturbance.kind == 'sinusoid_bank' else ''})"
    )


@app.command()
@_guard
def validate(
    specs: Annotated[list[Path] | None, typer.Argument(help="Spec files to check.")] = None,
    set_: SetOpt = None,
    seed: SeedOpt = None,
    explain: Annotated[bool, typer.Option("--explain", help="Print every spec field with its description.")] = False,
    trust_code: TrustOpt = False,
) -> None:
    """Check specs; print a one-line summary of each (exit 2 if any is invalid)."""

    if explain:
        from e2eqp_cli.config.explain import explain_schema

        out.print(explain_schema(), highlight=False, markup=False)
        if not specs:
            return
    if not specs:
        raise SpecError("validate: give at least one spec file (or --explain)")
    bad = 0
    for path in specs:
        try:
            from e2eqp_cli.assemble import check_buildable, check_sweep

            _edge_defaults()
            ls = _load(path, set_, seed, trust_code)
            check_buildable(ls)  # validate means "will train": everything train builds, no rollout
            check_sweep(ls)
        except SpecError as exc:
            bad += 1
            err.print(f"[bold red]error:[/] {_esc(exc)}", highlight=False, soft_wrap=True)
            continue
        out.print(f"[green]ok[/] {_esc(path)}: {_esc(_summary(ls))}", highlight=False, soft_wrap=True)
        from e2eqp_cli.spec_compose import extends_chain

        chain = extends_chain(path)
        if chain:
            rel = [os.path.relpath(c) if not os.path.relpath(c).startswith("../..") else str(c) for c in chain]
            out.print(_esc(f"   extends {' -> '.join(rel)} (merged; `e2eqp show` prints the result)"), highlight=False, soft_wrap=True)
    if bad:
        raise typer.Exit(2)


@app.command()
@_guard
def show(
    target: Annotated[Path, typer.Argument(help="Spec file, or a run directory (then also its learned parameters).")],
    set_: SetOpt = None,
    seed: SeedOpt = None,
    trust_code: TrustOpt = False,
) -> None:
    """Print the resolved spec (defaults filled in) and the policy's QP: sizes, dependencies, math.
    On a run directory, also the learned parameters (Q, R, P, L, network weight shapes, the
    equivalent linear gain where one exists). Piped to a file, the output is valid YAML (the QP
    and the parameters as comments)."""
    from e2eqp_cli.config import resolved_yaml

    _edge_defaults()
    run = None
    if Path(target).is_dir():
        from e2eqp_cli.config import load_spec
        from e2eqp_cli.runs import RunDir, read_spec_file, resolve_target, run_user_code

        run = RunDir(resolve_target(Path(target), Path("."))[0])
        code = run_user_code(run)
        ls = load_spec(run.resolved, _overrides(set_, seed), text=read_spec_file(run.resolved))
    else:
        code = None
        ls = _load(target, set_, seed, trust_code)
    yaml_text = resolved_yaml(ls.spec)
    from e2eqp_cli.assemble import build_experiment

    exp = build_experiment(ls)
    sections = [("policy QP", exp.policy.describe())]
    if run is not None:
        from e2eqp_cli.runs import load_checkpoint
        from e2eqp_cli.showrun import describe_parameters

        ck = load_checkpoint(run.checkpoint) if run.checkpoint.exists() else None
        if ck is not None:
            exp.load_state_dict(ck["model"])
        head = f"run {run.path}" + (f" (executes user code {code})" if code else "")
        sections.append((f"learned parameters — {head}", describe_parameters(exp, ck)))
    title = f"{ls.spec.name} — resolved spec" + (f" of run {run.path}" if run is not None else "")
    if out.is_terminal:
        out.rule(f"[bold]{title}[/]")
        out.print(yaml_text, highlight=False, markup=False)
        for name, body in sections:
            out.rule(name)
            out.print(body, highlight=False, markup=False)
    else:  # a file or a pipe: plain YAML, everything else as comments
        sys.stdout.write(f"# {title}\n{yaml_text}")
        for name, body in sections:
            sys.stdout.write(f"\n# --- {name}\n" + "".join(f"# {line}\n".replace("# \n", "#\n") for line in body.splitlines()))
        sys.stdout.flush()


@app.command()
@_guard
def train(
    spec: Annotated[Path | None, typer.Argument(help="Spec file (optional with --resume: the run's own spec is used).")] = None,
    set_: SetOpt = None,
    seed: SeedOpt = None,
    out_dir: OutOpt = Path("runs"),
    resume: Annotated[Path | None, typer.Option("--resume", help="Run directory to continue from its checkpoint (its own spec and overrides; --set train.iterations=N larger extends it).")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress output.")] = False,
    trust_code: TrustOpt = False,
) -> None:
    """Train the spec's policy; writes a run directory (spec, metrics, checkpoint, MCAP)."""
    from e2eqp_cli.train import run_training

    _edge_defaults()
    if resume is not None:
        ls = _prepare_resume(Path(resume), spec, set_, seed, trust_code)
    elif spec is None:
        raise SpecError("train: give a spec file (or --resume RUN to continue a run)")
    else:
        ls = _load(spec, set_, seed, trust_code)
    from e2eqp_cli.runs import release_locks

    try:
        with _progress(quiet, ls.spec.train.iterations, f"training {ls.spec.name}") as progress:
            result = run_training(ls, out_dir, resume=resume, progress=progress)
    finally:
        release_locks()
    _check_not_all_skipped(result)
    out.print(f"[green]done[/]: {_esc(result.run_dir)}  (final loss {result.final_loss:.6g}, {result.wall_s:.1f} s)", highlight=False, soft_wrap=True)
    for line in result.notes:
        out.print(f"[yellow]note[/]: {_esc(line)}", highlight=False, soft_wrap=True)


def _prepare_resume(run_path: Path, spec: Path | None, set_, seed, trust_code: bool):
    """The spec to resume with: the run's own resolved spec (plus --set), or SPEC when given; any
    difference from the run other than a larger train.iterations is refused, listing the fields.
    Takes the run's lock and repairs a metrics line cut by a kill."""
    from e2eqp_cli.config import load_spec, resolved_yaml
    from e2eqp_cli.runs import RunDir, check_resume, load_checkpoint, read_spec_file, resolve_target

    run = RunDir(resolve_target(run_path, Path("."))[0])
    if not run.checkpoint.exists():
        raise SpecError(f"--resume {run_path}: no checkpoint.pt in that directory")
    run.lock()
    if spec is None:
        ls = load_spec(run.resolved, _overrides(set_, seed), text=read_spec_file(run.resolved))
        origin = run.origin
        if origin.exists():  # the run's own overrides travel with it (they are in resolved.yaml already)
            import json

            ls.overrides = list(json.loads(origin.read_text()).get("overrides", [])) + ls.overrides
    else:
        ls = _load(spec, set_, seed, trust_code)
    ck = load_checkpoint(run.checkpoint)
    new = resolved_yaml(ls.spec)
    ext = check_resume(ck.get("resolved", ""), new, run_path)
    if ext is not None or spec is not None:  # the run's resolved.yaml follows the extended spec
        from e2eqp_cli.runs import atomic_write_text

        atomic_write_text(run.resolved, new)
    run.repair_metrics()
    if run.mcap.exists():  # the resumed log is read back and rewritten: refuse a broken one up front
        from e2eqp_cli.logs.mcap import read_mcap

        try:
            read_mcap(run.mcap)
        except Exception as exc:  # noqa: BLE001 - the mcap reader raises many types on a bad file
            raise SpecError(f"{run.mcap}: truncated or not an e2eqp MCAP file ({type(exc).__name__}: "
                            f"{str(exc).splitlines()[0][:160] if str(exc) else ''}); move it away to resume without it") from None
    return ls


def _check_not_all_skipped(result) -> None:
    """A run in which no optimizer step was taken did not train: exit 1, not "final loss nan"."""
    from e2eqp_cli.errors import RunError
    from e2eqp_cli.runs import RunDir

    rows = [r for r in RunDir(result.run_dir).read_metrics() if "iteration" in r]
    if rows and all(r.get("skipped") for r in rows):
        raise RunError(f"training diverged: every one of the {len(rows)} logged steps was skipped "
                       f"(last: {rows[-1]['skipped']}); parameters are the initial ones; run directory {result.run_dir}")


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
    shard: Annotated[int | None, typer.Option("--shard", min=1, help="Vehicles per seeded shard of the fleet (default 10000; part of the fleet's definition: a fleet of one shard is the single-batch fleet).")] = None,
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


def main() -> None:
    app()


if __name__ == "__main__":
    main()
