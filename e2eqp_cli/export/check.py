"""check.json: the exported policy against the torch policy on seeded observations, and along
closed-loop rollouts driven by the exported controller (with its estimator)."""

from __future__ import annotations

import ctypes
import math
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import torch

from e2eqp_cli.errors import RunError

CFLAGS = ["-O2", "-std=c99", "-Wall", "-Werror"]


# ------------------------------------------------------------------------------ observations
def observations(exp, n: int, seed: int) -> np.ndarray:
    """n seeded observations: half taken from closed-loop rollouts of the trained policy on the
    spec's evaluation setting, half of them perturbed (0.25 × the per-coordinate spread), so
    that constraints become active and inactive in new combinations."""
    from e2eqp_cli.evaluate import evaluate_experiment

    spec = exp.spec
    T = spec.eval.horizon or spec.objective.horizon
    fleet = max(2, math.ceil(n / T))
    traj, _, _ = evaluate_experiment(exp, fleet=fleet, seed=seed, keep=True)
    obs = traj.obs.reshape(-1, traj.obs.shape[-1]).double().numpy()
    obs = obs[np.isfinite(obs).all(1)]
    rng = np.random.default_rng(seed)
    pick = obs[rng.choice(obs.shape[0], size=n, replace=obs.shape[0] < n)]
    spread = obs.std(0) + 1e-3 * (1 + np.abs(obs).mean(0))
    half = n // 2
    pick[half:] = pick[half:] + 0.25 * spread * rng.standard_normal((n - half, obs.shape[1]))
    return np.ascontiguousarray(pick)


def torch_actions(policy, obs: np.ndarray, chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """(u, status) of the torch policy (the fallback input where its QP failed, as in a rollout)."""
    us, sts = [], []
    with torch.no_grad():
        for i in range(0, obs.shape[0], chunk):
            o = torch.as_tensor(obs[i:i + chunk], dtype=policy.dtype)
            u, info = policy(o)
            st = torch.zeros(o.shape[0], dtype=torch.long) if info is None else info.status
            if info is not None and bool((st != 0).any()):
                u = torch.where((st != 0)[:, None], policy.fallback_input(o.shape[0]).to(u), u)
            us.append(u.double().numpy())
            sts.append(st.numpy())
    return np.concatenate(us), np.concatenate(sts)


def compare(u_ref: np.ndarray, u: np.ndarray) -> dict:
    d = np.abs(u - u_ref)
    rel = d / (1.0 + np.abs(u_ref))
    return {"max_abs_du": float(d.max()), "max_rel_du": float(rel.max()),
            "max_abs_du_per_input": d.max(0).tolist(), "n": int(u.shape[0])}


# ------------------------------------------------------------------------------ closed loop
def closed_loop(exp, make_controller, *, members: int = 4, seed: int = 7, T: int | None = None) -> dict:
    """The torch rollout of a seeded batch vs the same plant, noise and disturbances driven by the
    exported controller (measurement in, input out). Reports max |Δx| and |Δu| over the rollout."""
    from e2eqp_cli.rollout import rollout
    from e2eqp_cli.sampling import sample_batch

    spec, plant, est = exp.spec, exp.plant, exp.estimator
    T = T or spec.eval.horizon or spec.objective.horizon
    gen = torch.Generator().manual_seed(seed)
    batch = sample_batch(spec, plant, n_plants=members, n_rollouts=1, T=T, gen=gen,
                         init=spec.eval.initial_state, randomize=spec.eval.randomize if spec.eval.randomize is not None else spec.plant.randomize,
                         plant_sampling="random", dtype=exp.dtype, disturbance=spec.eval.disturbance)
    with torch.no_grad():
        ref = rollout(plant, exp.policy, est, batch, T, keep_obs=True)
    noise = float(getattr(est, "noise", 0.0))
    kind = getattr(est, "kind", "none")
    B = batch.x0.shape[0]
    ctrls = [make_controller() for _ in range(B)]
    x = batch.x0
    xs, us, bad = [x], [], 0
    with torch.no_grad():
        y = plant.output(x) + noise * batch.v[0]
        for i, c in enumerate(ctrls):
            c.init((x if kind == "none" else y)[i].double().numpy())
        for t in range(T):
            meas = (x if kind == "none" else y).double().numpy()
            out = [c.step(meas[i]) for i, c in enumerate(ctrls)]
            bad += sum(int(s != 0) for _, s in out)
            u = torch.as_tensor(np.stack([o[0] for o in out]), dtype=exp.dtype)
            x = plant.step(x, u, batch.w[t], batch.p)
            y = plant.output(x) + noise * batch.v[min(t + 1, batch.v.shape[0] - 1)]
            xs.append(x)
            us.append(u)
    X, Uc = torch.stack(xs).numpy(), torch.stack(us).numpy()
    Xr, Ur = ref.x.numpy(), ref.u.numpy()
    dx = np.abs(X - Xr)
    # the exported policy at the torch rollout's own observations (no drift of the loop)
    ob = ref.obs.reshape(-1, ref.obs.shape[-1]).double().numpy()
    ua = np.stack([ctrls[0].policy(o)[0] for o in ob])
    da = np.abs(ua - Ur.reshape(-1, Ur.shape[-1]))
    return {"members": B, "steps": T, "max_abs_dx": float(dx.max()),
            "max_rel_dx": float((dx / (1 + np.abs(Xr))).max()),
            "max_abs_du": float(np.abs(Uc - Ur).max()),
            "max_rel_du": float((np.abs(Uc - Ur) / (1 + np.abs(Ur))).max()),
            "along_torch_trajectory": {"max_abs_du": float(da.max()),
                                       "max_rel_du": float((da / (1 + np.abs(Ur.reshape(da.shape)))).max())},
            "torch_qp_failures": int(ref.qp_failures), "export_nonzero_status": bad,
            "final_state_torch": Xr[-1, 0].tolist(), "final_state_export": X[-1, 0].tolist()}


# ------------------------------------------------------------------------------ C
def find_cc() -> str | None:
    for c in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if c and shutil.which(c):
            return shutil.which(c)
    return None


def compile_c(cdir: Path, prefix: str, float32: bool, cc: str | None = None) -> dict:
    """Build the harness executable and a shared library (for the closed loop) of one precision."""
    cc = cc or find_cc()
    if cc is None:
        raise RunError("export --to c: no C compiler found (set CC, or install cc/gcc/clang) to build and check the library")
    tag = "f32" if float32 else "f64"
    defs = ["-DE2EQP_FLOAT32"] if float32 else []
    src = cdir / f"{prefix}_policy.c"
    exe = cdir / f"harness_{tag}"
    so = cdir / f"lib{prefix}_policy_{tag}.so"
    cmds = [[cc, *CFLAGS, *defs, "-o", str(exe), str(cdir / "harness.c"), str(src), "-lm"],
            [cc, *CFLAGS, *defs, "-fPIC", "-shared", "-o", str(so), str(src), "-lm"]]
    for cmd in cmds:
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            raise RunError(f"export --to c: `{' '.join(cmd)}` failed:\n{r.stderr.strip()}")
    return {"exe": exe, "so": so, "command": " ".join(cmds[0]).replace(str(cdir) + "/", "")}


def run_harness(exe: Path, obs: np.ndarray, nu: int, work: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(u, ns per call, status) from the harness on the observations."""
    fo, fu, ft = work / "obs.bin", work / "u.bin", work / "times.bin"
    np.ascontiguousarray(obs, dtype="<f8").tofile(fo)
    r = subprocess.run([str(exe), str(fo), str(obs.shape[0]), str(fu), str(ft)], capture_output=True, text=True)
    if r.returncode != 0:
        raise RunError(f"export --to c: the harness failed: {r.stderr.strip()}")
    u = np.fromfile(fu, dtype="<f8").reshape(obs.shape[0], nu)
    rec = np.fromfile(ft, dtype=np.dtype([("ns", "<f8"), ("st", "<i4")]))
    for f in (fo, fu, ft):
        f.unlink()
    return u, rec["ns"], rec["st"]


class CController:
    """The compiled library through ctypes: init(meas), step(meas) -> (u, status), policy(obs); each
    controller owns its workspace (the library is reentrant), so several may share one library."""

    def __init__(self, so: Path, prefix: str, nu: int, n_meas: int, n_obs: int, float32: bool):
        self.lib = ctypes.CDLL(str(so))
        self.real = ctypes.c_float if float32 else ctypes.c_double
        self.npr = np.float32 if float32 else np.float64
        self.nu, self.n_meas, self.n_obs = nu, n_meas, n_obs
        self.f_init = getattr(self.lib, f"{prefix}_init")
        self.f_step = getattr(self.lib, f"{prefix}_step")
        self.f_pol = getattr(self.lib, f"{prefix}_policy")
        self.f_step.restype = ctypes.c_int
        self.f_pol.restype = ctypes.c_int
        size = getattr(self.lib, f"{prefix}_workspace_size")
        size.restype = ctypes.c_ulong
        self.state = (ctypes.c_double * (int(size()) // 8 + 1))()  # the workspace, 8-byte aligned

    def _ptr(self, a):
        return a.ctypes.data_as(ctypes.POINTER(self.real))

    def init(self, meas):
        m = np.ascontiguousarray(meas, dtype=self.npr)
        self.f_init(self.state, self._ptr(m))

    def step(self, meas):
        m = np.ascontiguousarray(meas, dtype=self.npr)
        u = np.zeros(self.nu, dtype=self.npr)
        st = self.f_step(self.state, self._ptr(m), self._ptr(u))
        return u.astype(np.float64), st

    def policy(self, obs):
        o = np.ascontiguousarray(obs, dtype=self.npr)
        u = np.zeros(self.nu, dtype=self.npr)
        it = ctypes.c_int(0)
        st = self.f_pol(self.state, self._ptr(o), self._ptr(u), ctypes.byref(it))
        return u.astype(np.float64), st
