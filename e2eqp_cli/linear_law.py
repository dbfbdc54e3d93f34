"""The linear-plant numbers of `e2eqp analyze` (see `e2eqp_cli.analyze`, which re-exports every
name): the operating point, the linearity checks of the plant and of the policy's local law
(`local_gain`, `linear_radius`), the closed loop w → e (eigenvalues, H2 and H∞ norms,
σ_max curve) and the true worst-case H∞ norm over a grid of a randomized family."""

from __future__ import annotations

import itertools
import math

import numpy as np
import torch

#: points per randomized parameter of the worst-case grid (fewer when there are many parameters)
FAMILY_POINTS = 41
#: most plants on the worst-case grid
FAMILY_MAX = 2000
#: uniform frequency grid (rad/sample) of the vectorized family sweep; the worst plants are then
#: refined exactly with `hinf_norm`
N_OMEGA = 1024
#: relative deviation from the linear law below which the law "holds" at a radius
LINEAR_RTOL = 1e-6


# ------------------------------------------------------------------------- linearity checks
def operating_point(plant) -> tuple[str, np.ndarray, np.ndarray]:
    """(name, x_op, u_op) of the plant's first declared equilibrium (the origin if none)."""
    ops = plant.operating_points()
    if "origin" in ops:
        name = "origin"
    elif ops:
        name = next(iter(ops))
    else:
        return "origin", np.zeros(plant.nx), np.zeros(plant.nu)
    x0, u0 = ops[name]()
    return name, np.asarray(x0, dtype=np.float64), np.asarray(u0, dtype=np.float64)


def plant_is_linear(plant, x_op, u_op, p: dict | None = None, seed: int = 0) -> tuple[bool, float]:
    """Whether f(x, u, w) = f(x_op, u_op, 0) + A δx + B δu + Bw w holds at random points of
    unit scale (relative residual < 1e-9): (linear?, the largest relative residual)."""
    A, B, Bw = (t.numpy() for t in plant.linearize(torch.as_tensor(x_op), torch.as_tensor(u_op), p))
    g = torch.Generator().manual_seed(seed)
    M = 8
    dx = torch.randn(M, plant.nx, generator=g, dtype=torch.float64)
    du = torch.randn(M, plant.nu, generator=g, dtype=torch.float64)
    w = torch.randn(M, plant.nw, generator=g, dtype=torch.float64)
    x = torch.as_tensor(x_op)[None] + dx
    u = torch.as_tensor(u_op)[None] + du
    pb = {k: torch.full((M,), float(v), dtype=torch.float64) for k, v in (p or {}).items()}
    with torch.no_grad():
        f = plant.step(x, u, w, pb).numpy()
        f0 = plant.step(torch.as_tensor(x_op)[None], torch.as_tensor(u_op)[None], None,
                        {k: v[:1] for k, v in pb.items()}).numpy()
    pred = f0 + dx.numpy() @ A.T + du.numpy() @ B.T + (w.numpy() @ Bw.T if plant.nw else 0.0)
    res = float(np.abs(f - pred).max() / max(1.0, np.abs(f).max()))
    return res < 1e-9, res


def local_gain(policy, x_op: np.ndarray, dtype=torch.float64) -> tuple[np.ndarray, np.ndarray]:
    """(u(x_op), K) with K = −∂u/∂x at x_op (nu, nx), by autograd through the policy (the QP
    layer's implicit derivative: the affine law of the active set at x_op)."""
    x = torch.as_tensor(x_op, dtype=dtype)

    def f(z):
        u, _ = policy(z[None])
        return u[0]

    with torch.no_grad():
        u0 = f(x).double().numpy()
    J = torch.autograd.functional.jacobian(f, x)
    return u0, -J.double().numpy()


def linear_radius(policy, x_op, u_op_pol, K, scales=None, seed: int = 0, dtype=torch.float64) -> dict:
    """The largest tested radius r (‖δx‖∞) at which u(x_op + δx) = u(x_op) − K δx holds for
    random directions (relative error < LINEAR_RTOL), and the error at each radius."""
    if scales is None:
        scales = [1e-3, 1e-2, 1e-1, 1.0, 10.0]
    g = torch.Generator().manual_seed(seed)
    nx = len(x_op)
    D = torch.rand(16, nx, generator=g, dtype=torch.float64) * 2 - 1
    D = torch.cat([D, torch.eye(nx, dtype=torch.float64), -torch.eye(nx, dtype=torch.float64)])
    errs, holds, ok = [], 0.0, True
    for r in scales:
        dx = r * D
        with torch.no_grad():
            u, _ = policy((torch.as_tensor(x_op)[None] + dx).to(dtype))
        u = u.double().numpy()
        pred = u_op_pol[None] - dx.numpy() @ K.T
        e = float(np.abs(u - pred).max() / max(1e-12, np.abs(pred - u_op_pol[None]).max()))
        errs.append(e)
        ok = ok and e < LINEAR_RTOL
        if ok:
            holds = r
    return {"radius": holds, "scales": list(scales), "relative_error": errs}


# ------------------------------------------------------------------------- closed-loop numbers
def _perf_weights(spec, nx: int, nu: int) -> tuple[np.ndarray, np.ndarray, str]:
    from e2eqp_cli.policies.linear_gain import _loss_weights

    loss = spec.objective.loss
    Q, R = _loss_weights(loss, nx, nu)
    what = "Q_e, R_e of the gain-ratio loss" if loss.kind == "gain_ratio" else "Q, R of the quadratic loss"
    return Q, R, what


def _closed_loop(A, B, Bw, K, Qe, Re):
    """(Acl, Bcl, Ccl, Dcl) of w → e; R may be only PSD here (a quadratic loss with R = 0)."""
    from e2eqp_cli.baselines import closed_loop
    from e2eqp_cli.baselines._checks import psd_sqrt

    if np.linalg.eigvalsh(0.5 * (Re + Re.T)).min() > 0:
        return closed_loop(A, B, Bw, K, Qe, Re)
    Acl = A - B @ K
    C = np.vstack([psd_sqrt(Qe), -psd_sqrt(Re) @ K])
    return Acl, Bw.copy(), C, np.zeros((C.shape[0], Bw.shape[1]))


def gain_numbers(K, A, B, Bw, Qe, Re) -> dict:
    """Eigenvalues, spectral radius, H2 and H∞ norm (and its peak frequency) of w → e under u = −Kx."""
    from e2eqp_cli.baselines import h2_norm, hinf_norm

    cl = _closed_loop(A, B, Bw, np.atleast_2d(K), Qe, Re)
    eig = np.linalg.eigvals(cl[0])
    hinf, w = hinf_norm(*cl, return_omega=True)
    return {
        "K": np.atleast_2d(K).tolist(),
        "eigenvalues": [[float(z.real), float(z.imag)] for z in eig],
        "spectral_radius": float(np.abs(eig).max()),
        "h2_norm": h2_norm(*cl),
        "hinf_norm": float(hinf),
        "hinf_omega": float(w),
    }


def sigma_curve(K, A, B, Bw, Qe, Re, omegas) -> np.ndarray:
    """σ_max T(e^{jω}) of w → e at each ω (inf where unstable)."""
    from e2eqp_cli.baselines import freq_gain

    return freq_gain(*_closed_loop(A, B, Bw, np.atleast_2d(K), Qe, Re), omegas)


def family_grid(randomize: dict, n: int = FAMILY_POINTS, max_points: int = FAMILY_MAX) -> tuple[list[str], np.ndarray]:
    """Names and a tensor grid (vertices included) over the randomized parameters' supports."""
    names = list(randomize)
    if not names:
        return [], np.zeros((1, 0))
    per = max(2, min(n, int(math.floor(max_points ** (1.0 / len(names))))))
    axes = []
    for k in names:
        lo, hi = (float(v) for v in randomize[k].support)
        axes.append(np.linspace(lo, hi, per) if hi > lo else np.array([lo]))
    return names, np.array(list(itertools.product(*axes)))


def _linearize_at(plant, x_op, u_op, names, point):
    A, B, Bw = plant.linearize(torch.as_tensor(x_op), torch.as_tensor(u_op),
                               {k: float(v) for k, v in zip(names, point)})
    return A.numpy(), B.numpy(), Bw.numpy()


def family_worst_hinf(gains: dict[str, np.ndarray], plant, x_op, u_op, randomize, Bw_nom, Qe, Re,
                      refine: int = 4, n: int = FAMILY_POINTS) -> tuple[dict, dict]:
    """True worst-case H∞ norm over a grid of the family, per gain (name -> K).

    A vectorized sweep of σ_max on N_OMEGA frequencies over every grid plant locates each gain's
    worst plants; the `refine` worst are evaluated exactly with `baselines.hinf_norm`. The
    disturbance input is the nominal plant's (as in the LMI design). Returns (per gain:
    {value, params, omega}, {grid points, names})."""
    from e2eqp_cli.baselines import hinf_norm
    from e2eqp_cli.baselines._checks import psd_sqrt

    names, pts = family_grid(randomize, n)
    mats = [_linearize_at(plant, x_op, u_op, names, pt) for pt in pts]
    A = np.stack([m[0] for m in mats])
    B = np.stack([m[1] for m in mats])
    n = A.shape[1]
    om = np.linspace(0.0, math.pi, N_OMEGA)
    z = np.exp(1j * om)
    out = {}
    for label, K in gains.items():
        K = np.atleast_2d(K)
        Acl = A - B @ K
        rho = np.abs(np.linalg.eigvals(Acl)).max(axis=1)
        if np.any(rho >= 1.0 - 1e-12):
            i = int(np.argmax(rho))
            out[label] = {"value": math.inf, "params": dict(zip(names, pts[i].tolist())), "omega": math.nan,
                          "unstable_plants": int((rho >= 1.0 - 1e-12).sum())}
            continue
        C = np.vstack([psd_sqrt(Qe), -psd_sqrt(Re) @ K])
        Mz = z[None, :, None, None] * np.eye(n) - Acl[:, None]
        X = np.linalg.solve(Mz, np.broadcast_to(Bw_nom.astype(complex), Mz.shape[:2] + Bw_nom.shape))
        G = C @ X
        g = np.linalg.svd(G, compute_uv=False)[..., 0]
        peak = g.max(axis=1)
        best = (-1.0, 0, math.nan)
        for i in np.argsort(-peak)[:refine]:
            val, w = hinf_norm(*_closed_loop(A[i], B[i], Bw_nom, K, Qe, Re), return_omega=True)
            if val > best[0]:
                best = (float(val), int(i), float(w))
        val, i, w = best
        out[label] = {"value": val, "params": dict(zip(names, pts[i].tolist())), "omega": w}
    return out, {"names": names, "points": int(len(pts))}
