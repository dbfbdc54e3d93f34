"""The `e2eqp` command line. Only this module turns exceptions into messages and exit codes:
0 success, 1 a run that failed, 2 bad input (spec, path, option)."""

from __future__ import annotations

import functools
import importlib
import os
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

from e2eqp_cli.cli_progress import _progress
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


# the other command groups register on `app` when imported, in this order (the order `--help` lists):
# eval, analyze, compare, report; then sweep, reproduce, export
for _group in ("cli_eval", "cli_batch"):
    importlib.import_module(f"e2eqp_cli.{_group}")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
