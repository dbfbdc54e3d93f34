"""`e2eqp reproduce`: every paper experiment, then REPORT.md with figures and a claims table.

Each experiment is a module in `e2eqp_cli/experiments/` with
    NAME: str, TITLE: str,
    reproduce(ctx: Context) -> dict(figures=[Path], claims=[Claim-like dicts], notes=str)
and uses `ctx.train(spec, overrides)` / `ctx.evaluate(run, ...)`, which reuse a stage already
done with the same resolved spec and the same code (by hash) unless `--force`.
"""

from __future__ import annotations

import importlib
import json
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

from e2eqp_cli.errors import SpecError, did_you_mean

EXPERIMENTS = ["robust", "lander", "cartpole", "quadrotor", "deepc"]
_PACKAGE = Path(__file__).resolve().parent


def _specs_dir() -> Path:
    """The shipped specs: package data of an installed package (`e2eqp_cli/specs/`, see setup.py),
    else the checkout's top-level `specs/`."""
    installed = _PACKAGE / "specs"
    return installed if installed.is_dir() else _PACKAGE.parent / "specs"


SPECS_DIR = _specs_dir()
_FINGERPRINT: str | None = None


def code_fingerprint() -> str:
    """A hash of the package's source files and the torch version: a cached stage is reused only
    when both the resolved spec and the code that would produce it are the same (a solver change
    must not silently reuse runs trained by the old one)."""
    global _FINGERPRINT
    if _FINGERPRINT is None:
        import hashlib

        import torch

        hsh = hashlib.sha256(torch.__version__.encode())
        for f in sorted(_PACKAGE.rglob("*.py")):
            hsh.update(str(f.relative_to(_PACKAGE)).encode())
            hsh.update(f.read_bytes())
        _FINGERPRINT = hsh.hexdigest()[:16]
    return _FINGERPRINT


@dataclass
class Context:
    out_dir: Path
    quick: bool
    force: bool
    log: object = print
    stages: dict[str, float] = field(default_factory=dict)
    seeds: dict[str, int] = field(default_factory=dict)
    summaries: dict[str, dict] = field(default_factory=dict)
    #: the code's identity in the stage cache (default: `code_fingerprint()` of this package)
    fingerprint: str | None = None

    @property
    def runs(self) -> Path:
        return self.out_dir / "runs"

    def spec_path(self, name: str) -> Path:
        p = Path(name)
        return p if p.exists() else SPECS_DIR / name

    def load(self, spec: str, overrides: list[str] | None = None):
        from e2eqp_cli.config import load_spec

        return load_spec(self.spec_path(spec), list(overrides or []))

    def train(self, spec: str, overrides: list[str] | None = None, label: str | None = None) -> Path:
        """Train (or reuse a cached run with the same resolved spec); returns the run directory."""
        from e2eqp_cli.config import resolved_yaml
        from e2eqp_cli.runs import runs_of, spec_hash
        from e2eqp_cli.train import run_training

        ls = self.load(spec, overrides)
        h = spec_hash(resolved_yaml(ls.spec) + f"\n# e2eqp code {self.fingerprint or code_fingerprint()}\n")
        label = label or ls.spec.name
        self.seeds[label] = ls.spec.seed
        if not self.force:
            for r in reversed(runs_of(self.runs, ls.spec.name)):
                done = json.loads((r / "done.json").read_text()) if (r / "done.json").exists() else {}
                if done.get("hash") == h:
                    self.log(f"[{label}] reusing {r}")
                    self.stages[f"train {label} (cached; time of the original run)"] = float(done.get("wall_s", 0.0))
                    return r
        t0 = time.perf_counter()
        self.log(f"[{label}] training ({ls.spec.train.iterations} iterations)")
        res = run_training(ls, self.runs)
        self.stages[f"train {label}"] = time.perf_counter() - t0
        (res.run_dir / "done.json").write_text(json.dumps({"hash": h, "final_loss": res.final_loss, "wall_s": res.wall_s}))
        return res.run_dir

    def evaluate(self, run: Path, overrides: list[str] | None = None, fleet: int | None = None, label: str = "") -> dict:
        from e2eqp_cli.evaluate import run_evaluation

        t0 = time.perf_counter()
        res = run_evaluation(run, self.runs, overrides=overrides, fleet=fleet)
        key = label or run.parent.name
        self.stages[f"eval {key}"] = time.perf_counter() - t0
        self.summaries[key] = res.summary
        return res.summary


def _versions() -> dict[str, str]:
    from e2eqp_cli.runs import package_versions

    return package_versions()


def run_reproduce(out_dir: Path, *, quick: bool = False, only: list[str] | None = None, force: bool = False, console=None) -> Path:
    out_dir = Path(out_dir)
    names = list(only or EXPERIMENTS)
    for n in names:
        if n not in EXPERIMENTS:
            raise SpecError(f"--only: unknown experiment `{n}`; known: {', '.join(EXPERIMENTS)}.{did_you_mean(n, EXPERIMENTS)}")
    out_dir.mkdir(parents=True, exist_ok=True)
    log = (lambda s: console.print(s, highlight=False, markup=False)) if console is not None else (lambda s: None)
    ctx = Context(out_dir=out_dir, quick=quick, force=force, log=log)
    sections = []
    t_all = time.perf_counter()
    for n in names:
        log(f"== {n}")
        t0 = time.perf_counter()
        mod = importlib.import_module(f"e2eqp_cli.experiments.{n}")
        try:
            res = mod.reproduce(ctx)
        except Exception as exc:  # noqa: BLE001 - one experiment's failure is reported, the others still run
            if not isinstance(exc, (SpecError,)) and __import__("os").environ.get("E2EQP_DEBUG"):
                raise
            res = {"figures": [], "claims": [{"claim": f"{n} ran to completion", "paper": "—", "measured": f"failed: {type(exc).__name__}: {exc}", "holds": False, "crashed": True}], "notes": ""}
        res["wall_s"] = time.perf_counter() - t0
        sections.append((n, getattr(mod, "TITLE", n), res))
    summ = out_dir / "summaries"
    summ.mkdir(exist_ok=True)
    for key, data in ctx.summaries.items():  # eval summaries beside the report (runs/ holds the rest)
        from e2eqp_cli.runs import dumps_strict

        (summ / f"{key.replace('/', '_')}.json").write_text(dumps_strict(data))
    claims = [{"experiment": n, **c} for n, _t, r in sections for c in r.get("claims", [])]
    if quick:
        for c in claims:
            if _quick_na(c):
                c["holds"] = None
                c["judged"] = "n/a (quick)"
    (out_dir / "claims.json").write_text(json.dumps(claims, indent=2, default=str))
    path = out_dir / "REPORT.md"
    path.write_text(_report(sections, ctx, quick, time.perf_counter() - t_all))
    return path


def crashed_experiments(out_dir: Path) -> list[str]:
    """The experiments of the last `reproduce` into out_dir that raised instead of finishing."""
    p = Path(out_dir) / "claims.json"
    if not p.exists():
        return []
    return [c["experiment"] for c in json.loads(p.read_text()) if c.get("crashed")]


def _quick_na(c: dict) -> bool:
    """A claim the quick budget cannot judge: every claim, unless its experiment marks it
    `judged_in_quick: True` (a structural fact that holds at any budget, e.g. an exact
    equivalence). The measured value is still shown. A crash is never n/a."""
    return not c.get("crashed") and not c.get("judged_in_quick")


def _fmt_holds(h, quick: bool = False, claim: dict | None = None) -> str:
    if quick and claim is not None and _quick_na(claim):
        return "n/a (quick)"
    return {True: "yes", False: "**no**", None: "n/a"}[h]


def _report(sections, ctx: Context, quick: bool, wall: float) -> str:
    lines = ["# e2eqp reproduction report", ""]
    lines.append(f"Budget: {'quick (reduced iterations and fleets: numbers are not the paper-scale ones)' if quick else 'full'}; "
                 f"machine: {platform.machine()}, {platform.processor() or 'cpu'}, Python {platform.python_version()}; "
                 f"total wall time {wall:.0f} s.")
    lines += ["", "## Claims", "", "| experiment | claim | paper | measured | holds |", "|---|---|---|---|---|"]
    for n, _title, res in sections:
        for c in res.get("claims", []):
            lines.append(f"| {n} | {c['claim']} | {c['paper']} | {c['measured']} | {_fmt_holds(c.get('holds'), quick, c)} |")
    for _n, title, res in sections:
        lines += ["", f"## {title}", "", f"Wall time: {res['wall_s']:.0f} s.", ""]
        if res.get("notes"):
            lines += [res["notes"], ""]
        for f in res.get("figures", []):
            rel = Path(f).resolve().relative_to(ctx.out_dir.resolve()) if Path(f).resolve().is_relative_to(ctx.out_dir.resolve()) else Path(f)
            lines.append(f"![{Path(f).stem}]({rel})")
            lines.append("")
    lines += ["", "## Stages (wall time, s)", "", "| stage | s |", "|---|---|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in ctx.stages.items()]
    lines += [f"| **sum of stages** (cached stages count their original time) | {sum(ctx.stages.values()):.0f} |"]
    lines += ["", "## Seeds", "", "| run | seed |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in ctx.seeds.items()]
    lines += ["", "## Package versions", ""]
    lines += [f"- {k}: {v}" for k, v in _versions().items()]
    return "\n".join(lines) + "\n"
