"""`e2eqp show RUN`: the learned parameters of a run in readable form — the cost weights Q, R, P
of a model-based policy, an estimator's gain L, every learned tensor (values when small, shapes
always), and the equivalent linear gain u = u(0) − K x where the policy is linear near x = 0."""

from __future__ import annotations

import numpy as np
import torch

#: a tensor with at most this many entries is printed in full; larger ones by shape and norm
SMALL = 36


def _fmt(a: np.ndarray) -> str:
    a = np.asarray(a, dtype=float)
    if a.ndim == 0:
        return f"{float(a):.6g}"
    if a.ndim == 1:
        return "[" + ", ".join(f"{v:.6g}" for v in a) + "]"
    if a.ndim == 2:
        return "[" + ", ".join(_fmt(r) for r in a) + "]"
    return f"shape {tuple(a.shape)}"


def _matrix(name: str, t: torch.Tensor) -> str:
    a = t.detach().double().cpu().numpy()
    if a.ndim == 2 and a.shape[0] == a.shape[1] and np.allclose(a, np.diag(np.diag(a))):
        return f"{name} = diag({_fmt(np.diag(a))})"
    return f"{name} = {_fmt(a)}"


def linear_gain(policy, n: int, dtype) -> np.ndarray | None:
    """K (nu, n) with u(x) = u(0) − K x near x = 0, or None when the policy is not linear there
    (checked at two scales and at a random combination, relative 1e-7)."""
    eps = 1e-3
    g = torch.Generator().manual_seed(0)
    r = torch.randn(1, n, generator=g, dtype=dtype)
    obs = torch.cat([torch.zeros(1, n, dtype=dtype), eps * torch.eye(n, dtype=dtype), 2 * eps * torch.eye(n, dtype=dtype), eps * r])
    try:
        with torch.no_grad():
            u, _ = policy(obs)
    except Exception:  # noqa: BLE001 - a policy that cannot be probed this way has no gain to show
        return None
    u = u.double().cpu().numpy()
    if not np.isfinite(u).all():
        return None
    u0, u1, u2, ur = u[0], u[1:1 + n], u[1 + n:1 + 2 * n], u[-1]
    K = -(u1 - u0).T / eps
    scale = 1e-12 + np.abs(u1 - u0).max()
    if np.abs((u2 - u0) - 2 * (u1 - u0)).max() > 1e-7 * 2 * scale + 1e-12:
        return None
    if np.abs((ur - u0) - (-K @ (eps * r[0].double().numpy()))).max() > 1e-7 * (scale * n) + 1e-12:
        return None
    return K


def describe_parameters(exp, ck: dict | None) -> str:
    lines: list[str] = []
    if ck is None:
        lines.append("no checkpoint.pt yet: the parameters below are the initial ones")
    else:
        lines.append(f"checkpoint at iteration {ck.get('iteration', '?')}")
    pol, est = exp.policy, exp.estimator
    for name in ("Q", "R", "P"):
        if hasattr(type(pol), name) and isinstance(getattr(type(pol), name), property):
            try:
                lines.append(_matrix(name, getattr(pol, name)))
            except Exception:  # noqa: BLE001 - a policy without that weight
                pass
    for name in ("lambda_g", "lambda_y"):
        if hasattr(type(pol), name):
            lines.append(f"{name} = {float(getattr(pol, name)):.6g}")
    for name in ("L_x", "L_c"):
        if hasattr(est, name):
            lines.append(_matrix(f"L ({name})", getattr(est, name)))
    learned = exp.parameters()
    lines.append(f"learned tensors ({sum(p.numel() for p in learned.values())} values):" if learned else "learned tensors: none")
    for k, p in learned.items():
        a = p.detach().double().cpu().numpy()
        if a.size <= SMALL:
            lines.append(f"  {k}: shape {tuple(a.shape)} = {_fmt(a)}")
        else:
            lines.append(f"  {k}: shape {tuple(a.shape)}, norm {np.linalg.norm(a):.6g}")
    plant = exp.plant
    n_obs = getattr(pol, "n_obs", None)
    if getattr(pol, "obs_kind", "state") == "state" and n_obs == plant.nx and getattr(exp.spec.estimator, "kind", "none") == "none":
        K = linear_gain(pol, plant.nx, getattr(pol, "dtype", torch.float64))
        if K is not None:
            lines.append(f"equivalent linear gain near x = 0 (u = u(0) − K x, x = {', '.join(plant.state_names)}): K = {_fmt(K)}")
        else:
            lines.append("equivalent linear gain: none (the policy is not linear near x = 0)")
    return "\n".join(lines)
