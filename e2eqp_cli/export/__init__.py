"""`e2eqp export RUN --to {json,npz,c,onnx} --out DIR`: a trained policy leaves Python.

- json / npz: the policy as data (`extract`): fixed QP matrices, the affine maps from the
  observation to q, h, b, the readout, bounds, operating point, the estimator, the spec and run.
  `examples/read_policy.py` evaluates it with numpy alone.
- c: a C99 library (`cgen`): one header, one source, libm only, no heap, fixed iterations.
- onnx: projection / mlp as the explicit ReLU network (`onnx_export`).

Every export writes `check.json`: the exported policy against the torch policy on seeded
observations (max |Δu|) and along closed-loop rollouts; for C also the per-solve time here.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import numpy as np

from e2eqp_cli.errors import SpecError

TARGETS = ("json", "npz", "c", "onnx")


def _machine() -> str:
    import os

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} logical CPUs, {platform.system()} {platform.release()}"


def export_run(run: Path, to: str, out: Path, *, n_check: int = 10000, seed: int = 0, prefix: str = "e2eqp",
               check: bool = True, closed_loop_members: int = 4) -> dict:
    """Export the policy of a run directory; returns the check report (also written to check.json)."""
    from e2eqp_cli.export import data
    from e2eqp_cli.export.check import closed_loop, compare, observations, torch_actions
    from e2eqp_cli.export.extract import extract, load_run

    if to not in TARGETS:
        raise SpecError(f"export --to: unknown target `{to}`; allowed: {', '.join(TARGETS)}")
    if n_check < 1:
        raise SpecError(f"export --check-obs: expected a positive count, got {n_check}")
    exp, ck, rd = load_run(Path(run))
    ex = extract(exp, run_path=rd.path, checkpoint=ck)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SpecError(f"export --out: `{out}` exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    files: list[str] = []
    report: dict = {"target": to, "run": str(rd.path), "spec": exp.spec.name, "structure": ex["meta"]["structure"],
                    "estimator": ex["meta"]["estimator_kind"], "sizes": ex["meta"]["sizes"], "machine": _machine()}
    if to in ("json", "npz"):
        path = (data.write_json if to == "json" else data.write_npz)(ex, out / f"policy.{to}")
        files.append(path.name)
    elif to == "c":
        from e2eqp_cli.export.cgen import generate, harness_source

        hdr, src = generate(ex, prefix)
        (out / f"{prefix}_policy.h").write_text(hdr)
        (out / f"{prefix}_policy.c").write_text(src)
        (out / "harness.c").write_text(harness_source(prefix))
        data.write_json(ex, out / "policy.json")
        files += [f"{prefix}_policy.h", f"{prefix}_policy.c", "harness.c", "policy.json"]
    else:
        from e2eqp_cli.export.onnx_export import write

        write(ex, out / "policy.onnx")
        files.append("policy.onnx")
    report["files"] = files
    if check:
        t0 = time.perf_counter()
        obs = observations(exp, n_check, seed)
        u_ref, st_ref = torch_actions(exp.policy, obs)
        report["observations"] = {"n": int(obs.shape[0]), "seed": seed, "source": "closed-loop rollouts of the spec's "
                                  "evaluation setting (half as recorded, half perturbed by 0.25 × the per-coordinate spread)",
                                  "torch_qp_failures": int((st_ref != 0).sum())}
        report.update(_check_target(to, exp, ex, out, obs, u_ref, prefix, closed_loop_members, compare, closed_loop))
        report["check_wall_s"] = time.perf_counter() - t0
        report["relative"] = "|Δu| / (1 + |u_torch|), per input; the same for states"
    (out / "check.json").write_text(json.dumps(report, indent=2) + "\n")
    return report


def _check_target(to, exp, ex, out, obs, u_ref, prefix, members, compare, closed_loop) -> dict:
    from e2eqp_cli.export import data

    res: dict = {}
    if to in ("json", "npz"):
        loaded = data.load(out / f"policy.{to}")
        P = data.NumpyPolicy(loaded)
        U = np.array([P.policy(o)[0] for o in obs])
        res["numpy_vs_torch"] = compare(u_ref, U)
        res["closed_loop"] = closed_loop(exp, lambda: data.NumpyPolicy(loaded), members=members)
        return res
    if to == "onnx":
        from e2eqp_cli.export.onnx_export import OnnxController, session

        s = session(out / "policy.onnx")
        U = s.run(["u"], {"obs": obs})[0]
        res["onnxruntime_vs_torch"] = compare(u_ref, U)
        res["closed_loop"] = closed_loop(exp, lambda: OnnxController(out / "policy.onnx"), members=members)
        return res
    from e2eqp_cli.export.check import CController, compile_c, run_harness

    sz = ex["meta"]["sizes"]
    n_meas = ex["meta"]["estimator"]["n_meas"]
    for tag, f32 in (("float64", False), ("float32", True)):
        b = compile_c(out, prefix, f32)
        U, ns, st = run_harness(b["exe"], obs, sz["nu"], out)
        r = compare(u_ref, U)
        us = ns / 1e3
        r.update({"compile": b["command"], "status_counts": {str(k): int(v) for k, v in zip(*np.unique(st, return_counts=True))},
                  "us_per_call": {"median": float(np.median(us)), "p99": float(np.percentile(us, 99)),
                                  "max": float(us.max()), "mean": float(us.mean())}})
        so = b["so"]
        r["closed_loop"] = closed_loop(exp, lambda so=so, f32=f32: CController(so, prefix, sz["nu"], n_meas, sz["n_obs"], f32),
                                       members=members)
        res[f"c_{tag}"] = r
    return res


__all__ = ["export_run", "TARGETS"]
