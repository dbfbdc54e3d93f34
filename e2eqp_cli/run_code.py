"""The files a spec references, in a run directory: the user Python of a cvxpy policy (checked to
lie under the spec's folder, copied with its hash into run.json, hash-checked before it runs) and a
MuJoCo plant's model (copied to models/), so a run evaluates and exports on its own. Re-exported by
`runs`."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import TYPE_CHECKING

from e2eqp_cli.errors import SpecError

if TYPE_CHECKING:
    from e2eqp_cli.runs import RunDir


def user_code_ref(spec) -> tuple[str, str] | None:
    """(file, function) of the spec's user Python (a cvxpy policy's `problem:`), or None."""
    ref = getattr(spec.policy, "problem", None)
    if spec.policy.structure != "cvxpy" or not isinstance(ref, str) or ":" not in ref:
        return None
    f, fn = ref.rsplit(":", 1)
    return f, fn


def user_code_path(loaded) -> Path | None:
    ref = user_code_ref(loaded.spec)
    if ref is None:
        return None
    p = Path(ref[0])
    return p if p.is_absolute() else loaded.base_dir / p


def check_user_code(loaded, trust_code: bool) -> Path | None:
    """User Python runs only from a file under the spec's own folder, unless --trust-code."""
    p = user_code_path(loaded)
    if p is None or trust_code:
        return p
    base = loaded.base_dir.resolve()
    try:
        p.resolve().relative_to(base)
    except ValueError:
        raise _runs()._field_error(loaded, ("policy", "problem"), f"`{p}` is outside the spec's folder {base}; e2eqp runs "
                           "user Python only from under the spec's own folder (pass --trust-code to run it anyway)") from None
    return p


def sha256_file(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def copy_user_code(run: RunDir, loaded) -> None:
    """Copy the spec's user Python into the run directory at the same relative path (so that the
    run's resolved.yaml finds it there) and record its hash in run.json."""
    src = user_code_path(loaded)
    if src is None or not src.is_file():
        return
    ref = user_code_ref(loaded.spec)[0]
    rel = Path(ref)
    if rel.is_absolute() or ".." in rel.parts:
        rel = Path("code") / src.name  # only with --trust-code; eval of the run reads this copy
    dst = run.path / rel
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_bytes(src.read_bytes())
    rec = json.loads(run.origin.read_text()) if run.origin.exists() else {}
    rec["user_code"] = {"ref": ref, "source": str(src.resolve()), "copy": str(rel), "sha256": sha256_file(dst)}
    run.write_json(run.origin, rec)


def localize_references(run: RunDir, loaded) -> None:
    """Make the run directory self-contained: the files a spec references (a cvxpy policy's
    `problem` file, copied by `copy_user_code`; a MuJoCo plant's `model`, copied to models/) live in
    the run directory, and resolved.yaml names them by paths relative to it (a run loads against
    its own directory), so the run evaluates and exports after it is moved or the originals are gone.
    A MuJoCo model's own includes (meshes, <include> files) are not copied."""
    spec = loaded.spec.model_copy(deep=True)
    changed = False
    ref = user_code_ref(spec)
    rec = json.loads(run.origin.read_text()).get("user_code") if ref is not None and run.origin.exists() else None
    if rec and Path(rec["copy"]).as_posix() != ref[0]:
        spec.policy.problem = f"{Path(rec['copy']).as_posix()}:{ref[1]}"
        changed = True
    model = spec.plant.params.get("model") if spec.plant.kind == "mujoco" else None
    if isinstance(model, str) and model:
        src = Path(model) if Path(model).is_absolute() else loaded.base_dir / model
        if src.is_file():
            rel = (Path("models") / src.name).as_posix()
            (run.path / "models").mkdir(exist_ok=True)
            (run.path / rel).write_bytes(src.read_bytes())
            if model != rel:
                spec.plant.params = {**spec.plant.params, "model": rel}
                changed = True
    if changed:
        from e2eqp_cli.config import resolved_yaml

        _runs().atomic_write_text(run.resolved, resolved_yaml(spec))


def run_user_code(run: RunDir) -> Path | None:
    """The copied user Python a run directory executes (hash checked), or None."""
    if not run.origin.exists():
        return None
    try:
        rec = json.loads(run.origin.read_text()).get("user_code")
    except ValueError:
        return None
    if not rec:
        return None
    p = run.path / rec["copy"]
    if not p.is_file() or sha256_file(p) != rec["sha256"]:
        raise SpecError(f"{p}: the run's copy of its user code is missing or changed since training "
                        f"(sha256 recorded in {run.origin}); refusing to execute it")
    return p



def _runs():
    from e2eqp_cli import runs  # imported late: runs re-exports this module

    return runs
