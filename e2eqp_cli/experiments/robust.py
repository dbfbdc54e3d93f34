"""The paper's §III-B (Fig. 1 a–c): robust-control objectives recovered by the outer loss.

Four specs on the double integrator, all with the unconstrained MPC QP (action exactly linear,
``u = −K_θ x``), each compared with a classical design computed independently (numpy/scipy/
cvxpy in `e2eqp_cli.baselines`, never the torch pipeline):

- `di_h2`:  trapezoid mean of the sinusoid bank's squared gains  ->  K_H2 (dlqr), its H2 norm;
- `di_hinf`: max over the bank  ->  γ_min of static state feedback (game Riccati bisection);
- `di_entropic`: quadratic cost from random initial states, entropic risk over a plant grid,
  swept over β  ->  the average- vs worst-case Pareto front over the family;
- `di_robust_hinf`: max over plants × bank  ->  true worst-case H∞ over the family, against the
  common-Lyapunov LMI gain (certified bound and true value), the nominal K_H∞ and K_H2.

The learned gain is read off the policy exactly: ``K_θ = −[u(e_1) − u(0), …, u(e_n) − u(0)]``.
"True" norms are exact (Lyapunov / frequency sweep with Bruinsma–Steinbuch refinement), and
worst cases run over a 41×41 grid of the family, finer than the training grid.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import torch

NAME = "robust"
TITLE = "Robust control on the double integrator (§III-B, Fig. 1 a–c)"

SPECS = ("di_h2.yaml", "di_hinf.yaml", "di_entropic.yaml", "di_robust_hinf.yaml")
FAMILY_GRID = 41  # points per parameter of the "true" worst-case grid (finer than training's)
#: uniform frequency grid of the vectorized sweep (the worst plants are then refined exactly)
N_OMEGA = 1024


# ------------------------------------------------------------------------------ the policy gain
def policy_gain(policy, nx: int) -> np.ndarray:
    """The exact gain K (nu, nx) of a policy whose action is linear: u = u(0) − K x.

    Evaluates the policy at x = 0 and at the unit vectors e_i (one batch) and returns
    ``K[:, i] = −(u(e_i) − u(0))``. For an affine policy this is exact (no finite-difference step).
    """
    dtype = policy.dtype if hasattr(policy, "dtype") else torch.float64
    obs = torch.cat([torch.zeros(1, nx, dtype=dtype), torch.eye(nx, dtype=dtype)])
    with torch.no_grad():
        u, _ = policy(obs)
    return -(u[1:] - u[0]).T.double().cpu().numpy()


def load_run(run_dir: Path):
    """(loaded spec, experiment with the run's trained θ) of a run directory."""
    from e2eqp_cli.experiment import build_experiment
    from e2eqp_cli.spec import load_spec

    run_dir = Path(run_dir)
    ls = load_spec(run_dir / "resolved.yaml")
    exp = build_experiment(ls)
    ck = run_dir / "checkpoint.pt"
    if ck.exists():
        exp.load_state_dict(torch.load(ck, weights_only=True)["model"])
    return ls, exp


def set_theta(exp, values: dict[str, list[float]]) -> None:
    """Load a metrics row's `params` (flattened θ by qualified name) into the experiment."""
    params = exp.parameters()
    with torch.no_grad():
        for k, v in values.items():
            p = params[k]
            p.copy_(torch.as_tensor(v, dtype=p.dtype).reshape(p.shape))


def gain_history(run_dir: Path, exp, every: int = 1) -> tuple[list[int], np.ndarray]:
    """Iterations and gains K_θ (len, nu, nx) over training, replayed from metrics.jsonl `params`."""
    from e2eqp_cli.runs import RunDir

    rows = [r for r in RunDir(run_dir).read_metrics() if "params" in r]
    saved = {k: v.detach().clone() for k, v in exp.parameters().items()}
    its, Ks = [], []
    for j, r in enumerate(rows):
        if j % every and j != len(rows) - 1:
            continue
        set_theta(exp, r["params"])
        its.append(int(r["iteration"]))
        Ks.append(policy_gain(exp.policy, exp.plant.nx))
    set_theta(exp, {k: v.reshape(-1).tolist() for k, v in saved.items()})
    return its, (np.stack(Ks) if Ks else np.zeros((0, exp.plant.nu, exp.plant.nx)))


def sampled_objective(exp, spec) -> tuple[float, np.ndarray]:
    """The training objective L = ρ_p(ρ_w(J)) at the experiment's current θ on the training batch
    (the first batch the trainer draws from the spec's seed) and the per-rollout J (n_plants, M)."""
    from e2eqp_cli.sampling import rollouts_per_plant, sample_batch
    from e2eqp_cli.train import batch_loss

    gen = torch.Generator().manual_seed(spec.seed)
    T = spec.objective.horizon
    batch = sample_batch(
        spec,
        exp.plant,
        n_plants=spec.train.plants,
        n_rollouts=rollouts_per_plant(spec),
        T=T,
        gen=gen,
        dtype=exp.dtype,
    )
    with torch.no_grad():
        L, J, _, _ = batch_loss(exp, batch, T)
    return float(L), J.reshape(batch.n_plants, batch.n_rollouts).double().numpy()


def _empirical_second_moment(exp, spec) -> np.ndarray:
    """(1/M) Σ x0 x0ᵀ of the training batch's initial states (all of them, every plant)."""
    from e2eqp_cli.sampling import rollouts_per_plant, sample_batch

    gen = torch.Generator().manual_seed(spec.seed)
    b = sample_batch(
        spec,
        exp.plant,
        n_plants=spec.train.plants,
        n_rollouts=rollouts_per_plant(spec),
        T=1,
        gen=gen,
        dtype=exp.dtype,
    )
    x0 = b.x0.double().numpy()
    return x0.T @ x0 / len(x0)


# --------------------------------------------------------------------------- spec -> numbers
def _weight(v, n: int) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.ndim == 0:
        return float(a) * np.eye(n)
    if a.ndim == 1:
        return np.diag(a)
    return a


def plant_setting(spec) -> dict:
    """dt, nominal (b, c), family box (or None) of a double-integrator spec."""
    if spec.plant.kind != "double_integrator":
        from e2eqp_cli.errors import SpecError

        raise SpecError(
            f"robust experiment: expected plant kind double_integrator, got `{spec.plant.kind}`"
        )
    p = spec.plant.params
    out = {
        "dt": float(p.get("dt", 0.1)),
        "b": float(p.get("input_gain", 1.0)),
        "c": float(p.get("damping", 0.0)),
    }
    r = spec.plant.randomize
    out["b_range"] = tuple(r["input_gain"].support) if "input_gain" in r else (out["b"], out["b"])
    out["c_range"] = tuple(r["damping"].support) if "damping" in r else (out["c"], out["c"])
    out["family"] = bool(r)
    return out


def loss_weights(spec) -> tuple[np.ndarray, np.ndarray]:
    """(Q_e, R_e) of a gain-ratio loss or (Q, R) of a quadratic loss, as matrices (2×2, 1×1)."""
    c = spec.objective.loss
    if c.kind == "gain_ratio":
        return _weight(c.Q_e, 2), _weight(c.R_e, 1)
    return _weight(c.Q, 2), _weight(c.R, 1)


def second_moment(init, names=("position", "velocity")) -> np.ndarray:
    """E[x0 x0ᵀ] of an initial-state spec with independent coordinates (missing ones: 0)."""
    m, v = np.zeros(len(names)), np.zeros(len(names))
    for i, n in enumerate(names):
        d = init.states.get(n)
        if d is None:
            continue
        a = d.args
        if d.kind == "constant":
            m[i] = a[0]
        elif d.kind == "uniform":
            m[i], v[i] = 0.5 * (a[0] + a[1]), (a[1] - a[0]) ** 2 / 12.0
        elif d.kind == "normal":
            m[i], v[i] = a[0], a[1] ** 2
        elif d.kind == "choice":
            m[i], v[i] = float(np.mean(a)), float(np.var(a))
        else:
            raise ValueError(
                f"initial_state.states.{n}: no closed-form second moment for `{d.kind}`"
            )
    return np.outer(m, m) + np.diag(v)


# ---------------------------------------------------------------------- true family norms
def family_params(b_range, c_range, n: int = FAMILY_GRID) -> np.ndarray:
    """(n·n, 2) array of (b, c) on a tensor grid (vertices included)."""
    bs = np.linspace(b_range[0], b_range[1], n if b_range[1] > b_range[0] else 1)
    cs = np.linspace(c_range[0], c_range[1], n if c_range[1] > c_range[0] else 1)
    return np.array([(b, c) for b in bs for c in cs])


def _family_matrices(params: np.ndarray, dt: float):
    from e2eqp_cli.baselines import double_integrator

    mats = [double_integrator(b, c, dt) for b, c in params]
    return np.stack([m[0] for m in mats]), np.stack([m[1] for m in mats]), mats[0][2]


def family_freq_gains(K, params, dt, Qe, Re, omegas) -> np.ndarray:
    """σ_max of the closed loop w → e at each (plant, ω), (n_plants, n_ω); inf rows if unstable.
    Vectorized: e = [Qe^½; −Re^½ K](zI − A + BK)^{-1} Bw, one disturbance channel."""
    from e2eqp_cli.baselines._checks import psd_sqrt

    A, B, Bw = _family_matrices(params, dt)
    K = np.atleast_2d(np.asarray(K, dtype=np.float64))
    Acl = A - B @ K  # (P, n, n)
    C = np.vstack([psd_sqrt(Qe), -psd_sqrt(Re) @ K])
    n = Acl.shape[1]
    z = np.exp(1j * np.asarray(omegas))
    M = z[None, :, None, None] * np.eye(n) - Acl[:, None]  # (P, W, n, n)
    X = np.linalg.solve(M, np.broadcast_to(Bw.astype(complex), M.shape[:2] + Bw.shape))
    G = C @ X  # (P, W, ne, nw)
    g = (
        np.sqrt((np.abs(G) ** 2).sum(axis=(-2, -1)))
        if Bw.shape[1] == 1
        else np.linalg.svd(G, compute_uv=False)[..., 0]
    )
    rho = np.abs(np.linalg.eigvals(Acl)).max(axis=1)
    g[rho >= 1.0 - 1e-12] = np.inf
    return g


def family_worst_hinf(
    K, b_range, c_range, dt, Qe, Re, n: int = FAMILY_GRID, refine: int = 4
) -> dict:
    """True worst-case H∞ norm of u = −Kx over an n×n grid of the family: a vectorized sweep on
    a uniform ω grid (ends included) locates the worst plants; the `refine` worst are evaluated
    exactly with `baselines.hinf_norm` (certified to ~1e-9 relative)."""
    from e2eqp_cli.baselines import closed_loop, double_integrator, hinf_norm

    params = family_params(b_range, c_range, n)
    om = np.linspace(0.0, math.pi, N_OMEGA)
    g = family_freq_gains(K, params, dt, Qe, Re, om)
    peak = g.max(axis=1)
    if not np.all(np.isfinite(peak)):
        i = int(np.argmax(~np.isfinite(peak)))
        return {
            "value": math.inf,
            "b": float(params[i, 0]),
            "c": float(params[i, 1]),
            "omega": math.nan,
            "grid": int(len(params)),
        }
    best = (-1.0, 0, math.nan)
    for i in np.argsort(-peak)[:refine]:
        A, B, Bw = double_integrator(params[i, 0], params[i, 1], dt)
        val, w = hinf_norm(*closed_loop(A, B, Bw, K, Qe, Re), return_omega=True)
        if val > best[0]:
            best = (val, int(i), w)
    val, i, w = best
    return {
        "value": float(val),
        "b": float(params[i, 0]),
        "c": float(params[i, 1]),
        "omega": float(w),
        "grid": int(len(params)),
    }


def nominal_norms(K, s: dict, Qe, Re) -> dict:
    from e2eqp_cli.baselines import closed_loop, double_integrator, h2_norm, hinf_norm

    A, B, Bw = double_integrator(s["b"], s["c"], s["dt"])
    cl = closed_loop(A, B, Bw, K, Qe, Re)
    hinf, w = hinf_norm(*cl, return_omega=True)
    return {
        "h2_norm": h2_norm(*cl),
        "hinf_norm": hinf,
        "hinf_omega": w,
        "spectral_radius": float(np.abs(np.linalg.eigvals(cl[0])).max()),
    }


def quadratic_costs(K, params, dt, Q, R, S0) -> np.ndarray:
    """Infinite-horizon expected cost E[Σ_k x_kᵀQx_k + u_kᵀRu_k] = tr(P_K S0) per plant (inf if
    unstable), P_K = Acl ᵀ P_K Acl + Q + KᵀRK."""
    import scipy.linalg

    A, B, _ = _family_matrices(params, dt)
    K = np.atleast_2d(K)
    out = np.empty(len(params))
    for i in range(len(params)):
        Acl = A[i] - B[i] @ K
        if np.abs(np.linalg.eigvals(Acl)).max() >= 1.0:
            out[i] = math.inf
            continue
        P = scipy.linalg.solve_discrete_lyapunov(Acl.T, Q + K.T @ R @ K)
        out[i] = float(np.trace(P @ S0))
    return out


def baselines(s: dict, Qe, Re) -> dict:
    """K_H2, (K_H∞, γ_min) on the nominal plant and the LMI family gain (vertices of the box)."""
    from e2eqp_cli.baselines import (
        double_integrator,
        family_vertices,
        h2_optimal_gain,
        hinf_state_feedback,
        lmi_hinf_family,
    )

    A, B, Bw = double_integrator(s["b"], s["c"], s["dt"])
    K2 = h2_optimal_gain(A, B, Bw, Qe, Re)
    Kinf, gmin = hinf_state_feedback(A, B, Bw, Qe, Re)
    out = {
        "K_H2": K2,
        "K_Hinf": Kinf,
        "gamma_min": gmin,
        "nominal_K_H2": nominal_norms(K2, s, Qe, Re),
        "nominal_K_Hinf": nominal_norms(Kinf, s, Qe, Re),
    }
    if s["family"]:
        Kl, gc = lmi_hinf_family(family_vertices(s["b_range"], s["c_range"], s["dt"]), Bw, Qe, Re)
        out.update({"K_LMI": Kl, "gamma_cert": gc})
    return out


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def analyse_run(run_dir: Path, base: dict | None = None, history: bool = True) -> dict:
    """Everything the report needs about one run; writes `report.json` into the run directory."""
    from e2eqp_cli.runs import RunDir

    ls, exp = load_run(run_dir)
    spec = ls.spec
    s = plant_setting(spec)
    W1, W2 = loss_weights(spec)
    K = policy_gain(exp.policy, exp.plant.nx)
    rep: dict = {
        "spec": spec.name,
        "run": str(run_dir),
        "gain_K": K,
        "loss": spec.objective.loss.kind,
        "rho_w": spec.objective.over_disturbances.kind,
        "rho_p": spec.objective.over_plants.kind,
    }
    if spec.objective.over_plants.kind == "entropic":
        rep["beta"] = spec.objective.over_plants.beta
    L, J = sampled_objective(exp, spec)
    rep["sampled_objective"] = L
    if spec.objective.loss.kind == "gain_ratio":
        rep.update(nominal_norms(K, s, W1, W2))
        rep["weights"] = {"Q_e": W1, "R_e": W2}
        # the sampled objective approximates a squared norm: compare √L with the true norm
        rho_w = spec.objective.over_disturbances.kind
        if not s["family"]:
            true = (
                rep["h2_norm"]
                if rho_w == "trapezoid_mean"
                else rep["hinf_norm"]
                if rho_w == "max"
                else None
            )
            if true is not None:
                rep["sampled_norm"] = math.sqrt(L)
                rep["sampled_vs_true_rel"] = math.sqrt(L) / true - 1.0
            lo, hi = spec.disturbance.omega_range
            rep["bank"] = {"omega": np.linspace(lo, hi, J.shape[1]), "sqrt_G": np.sqrt(J[0])}
    else:
        A_nom = nominal_norms(K, s, np.eye(2), np.eye(1))
        rep.update(
            {
                "h2_norm": A_nom["h2_norm"],
                "hinf_norm": A_nom["hinf_norm"],
                "hinf_omega": A_nom["hinf_omega"],
                "spectral_radius": A_nom["spectral_radius"],
                "norm_weights": "Q_e = I, R_e = 1",
            }
        )
        rep["weights"] = {"Q": W1, "R": W2}
    if s["family"]:
        Qe, Re = (W1, W2) if spec.objective.loss.kind == "gain_ratio" else (np.eye(2), np.eye(1))
        wc = family_worst_hinf(K, s["b_range"], s["c_range"], s["dt"], Qe, Re)
        rep["worst_case_hinf"] = wc
        rep["family"] = {
            "b_range": s["b_range"],
            "c_range": s["c_range"],
            "grid": f"{FAMILY_GRID}×{FAMILY_GRID}",
        }
        if (
            spec.objective.loss.kind == "gain_ratio"
            and spec.objective.over_disturbances.kind == "max"
            and spec.objective.over_plants.kind == "max"
        ):
            rep["sampled_norm"] = math.sqrt(L)
            rep["sampled_vs_true_rel"] = math.sqrt(L) / wc["value"] - 1.0
        if spec.objective.loss.kind == "quadratic":
            S0 = second_moment(spec.initial_state)
            Jf = quadratic_costs(K, family_params(s["b_range"], s["c_range"]), s["dt"], W1, W2, S0)
            Jm = J.mean(axis=1)  # ρ_w = mean over initial states (sampled, finite horizon)
            rep["true_cost"] = {
                "mean": float(Jf.mean()),
                "max": float(Jf.max()),
                "grid": f"{FAMILY_GRID}×{FAMILY_GRID}",
                "E_x0x0T": S0,
            }
            rep["sampled_cost"] = {
                "mean": float(Jm.mean()),
                "max": float(Jm.max()),
                "plants": int(len(Jm)),
                "initial_states": int(J.shape[1]),
                "horizon_s": spec.objective.horizon * s["dt"],
                "E_x0x0T_hat": _empirical_second_moment(exp, spec),
            }
    if base is not None:
        rep["baselines"] = {k: v for k, v in base.items()}
    if history:
        its, Ks = gain_history(run_dir, exp)
        rep["gain_history"] = {"iterations": its, "K": Ks}
    RunDir(run_dir).write_json(Path(run_dir) / "report.json", _jsonable(rep))
    return rep


# ------------------------------------------------------------------------------------ figures
def _save(fig, path: Path, copies=()) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    for d in copies:
        d = Path(d) / "figures"
        d.mkdir(parents=True, exist_ok=True)
        shutil.copy(path, d / path.name)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def fig_1a(r2: dict, rinf: dict, base: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for ax, r, Kref, lab in (
        (axes[0], r2, base["K_H2"], "H2"),
        (axes[1], rinf, base["K_Hinf"], "H∞"),
    ):
        its, Ks = r["gain_history"]["iterations"], np.asarray(r["gain_history"]["K"])
        for j, c in enumerate(("C0", "C1")):
            ax.plot(its, Ks[:, 0, j], color=c, label=f"learned K[{j + 1}]")
            ax.axhline(
                Kref[0, j], color=c, ls="--", lw=1, label=f"K_{lab}[{j + 1}] = {Kref[0, j]:.3f}"
            )
        K = np.asarray(r["gain_K"])[0]
        ax.set_title(
            f"{lab}-type objective: K_θ = [{K[0]:.3f}, {K[1]:.3f}]\n"
            f"true ‖T‖₂ = {r['h2_norm']:.4f}, ‖T‖∞ = {r['hinf_norm']:.4f}",
            fontsize=9,
        )
        ax.set_xlabel("iteration")
        ax.set_ylabel("gain entry")
        ax.legend(fontsize=7)
    ax = axes[2]
    from e2eqp_cli.baselines import closed_loop, double_integrator, freq_gain

    A, B, Bw = double_integrator(1.0, 0.0, 0.1)
    Qe, Re = np.asarray(r2["weights"]["Q_e"]), np.asarray(r2["weights"]["R_e"])
    om = np.linspace(0, math.pi, 1024)
    for K, lab, st in (
        (np.asarray(r2["gain_K"]), "learned (H2-type)", "C0-"),
        (base["K_H2"], "K_H2", "C0--"),
        (np.asarray(rinf["gain_K"]), "learned (H∞-type)", "C1-"),
        (base["K_Hinf"], "K_H∞", "C1--"),
    ):
        ax.semilogx(om[1:], freq_gain(*closed_loop(A, B, Bw, K, Qe, Re), om[1:]), st, label=lab)
    for r, c, lab in ((r2, "C0", "H2"), (rinf, "C1", "H∞")):
        if "bank" in r:
            w, g = np.asarray(r["bank"]["omega"]), np.asarray(r["bank"]["sqrt_G"])
            ax.semilogx(
                w[1:], g[1:], ".", color=c, ms=4, label=f"sampled √G_j ({lab}-type, final θ)"
            )
    ax.axhline(
        base["gamma_min"], color="k", lw=0.8, ls=":", label=f"γ_min = {base['gamma_min']:.4f}"
    )
    ax.set_xlabel("ω (rad/sample)")
    ax.set_ylabel(r"$\sigma_{\max}\,T(e^{i\omega})$")
    ax.set_title("closed-loop gain w → e (nominal plant)", fontsize=9)
    ax.legend(fontsize=7)
    fig.suptitle("Fig. 1a: recovery of K_θ under H2- and H∞-type objectives", fontsize=10)
    fig.tight_layout()
    return _save(fig, path, [r2["run"], rinf["run"]])


def fig_1b(reps: list[dict], path: Path, ref: dict | None = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    x = [r["true_cost"]["mean"] for r in reps]
    y = [r["true_cost"]["max"] for r in reps]
    xs = [r["sampled_cost"]["mean"] for r in reps]
    ys = [r["sampled_cost"]["max"] for r in reps]
    for ax, (a, b), lab in (
        (axes[0], (x, y), f"true (exact, {FAMILY_GRID}×{FAMILY_GRID} family grid)"),
        (axes[1], (xs, ys), "sampled (training plants and initial states)"),
    ):
        ax.plot(a, b, "o-", color="C2")
        for r, ai, bi in zip(reps, a, b, strict=True):
            ax.annotate(
                f"β={r['beta']:g}", (ai, bi), textcoords="offset points", xytext=(5, 4), fontsize=8
            )
        ax.set_xlabel("average-case cost over the family")
        ax.tick_params(axis="x", labelrotation=30)
        ax.set_ylabel("worst-case cost over the family")
        ax.set_title(lab, fontsize=9)
    if ref is not None:
        axes[0].plot([ref["mean"]], [ref["max"]], "k*", label="K_H2 (nominal LQR)")
        axes[0].legend(fontsize=8)
    fig.suptitle(
        "Fig. 1b: entropic risk over the plant family traces average vs worst case", fontsize=10
    )
    fig.tight_layout()
    return _save(fig, path, [r["run"] for r in reps])


def fig_1c(rrob: dict, wc: dict, base: dict, path: Path, setting: dict, Qe, Re) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 4.2), gridspec_kw={"width_ratios": [1.1, 1]})
    labels = ["learned\nmax-max", "LMI\n(true)", "LMI\n(certified)", "nominal\nK_H∞", "K_H2"]
    vals = [
        rrob["worst_case_hinf"]["value"],
        wc["LMI"]["value"],
        base["gamma_cert"],
        wc["Hinf"]["value"],
        wc["H2"]["value"],
    ]
    colors = ["C2", "C0", "C9", "C1", "C3"]
    bars = ax.bar(labels, vals, color=colors)
    for bar, v in zip(bars, vals, strict=True):
        ax.text(
            bar.get_x() + bar.get_width() / 2, v, f"{v:.4f}", ha="center", va="bottom", fontsize=8
        )
    ax.axhline(
        base["gamma_min"],
        color="k",
        ls=":",
        lw=0.8,
        label=f"nominal γ_min = {base['gamma_min']:.4f}",
    )
    ax.set_ylim(min(vals + [base["gamma_min"]]) * 0.95, max(vals) * 1.04)
    ax.set_ylabel(f"worst-case H∞ norm over the family ({FAMILY_GRID}×{FAMILY_GRID} grid)")
    ax.set_title(
        f"sampled max-max objective √L = {rrob['sampled_norm']:.4f} "
        f"({rrob['sampled_vs_true_rel'] * 100:+.2f}% vs its true worst case)",
        fontsize=9,
    )
    ax.legend(fontsize=8)
    # where the worst case sits: max over c of the peak gain, as a function of b
    params = family_params(setting["b_range"], setting["c_range"])
    om = np.linspace(0.0, math.pi, N_OMEGA)
    bs = np.unique(params[:, 0])
    lo = math.inf
    for K, lab, c in (
        (np.asarray(rrob["gain_K"]), "learned max-max", "C2"),
        (base["K_LMI"], "LMI", "C0"),
        (base["K_Hinf"], "nominal K_H∞", "C1"),
    ):
        peak = family_freq_gains(K, params, setting["dt"], Qe, Re, om).max(axis=1)
        curve = [peak[params[:, 0] == b].max() for b in bs]
        lo = min(lo, min(curve))
        ax2.plot(bs, curve, color=c, label=lab)
    ax2.axhline(
        base["gamma_cert"],
        color="C9",
        ls="--",
        lw=0.8,
        label=f"LMI certificate {base['gamma_cert']:.4f}",
    )
    ax2.set_xlabel("input gain b (max over damping c)")
    ax2.set_ylabel("H∞ norm")
    ax2.set_ylim(
        lo - 0.02 * (max(vals[:4]) - lo) - 1e-3, max(vals[:4]) + 0.05 * (max(vals[:4]) - lo) + 1e-3
    )
    ax2.legend(fontsize=8)
    ax2.set_title(
        f"worst case over c ∈ [{setting['c_range'][0]:g}, {setting['c_range'][1]:g}] per b",
        fontsize=9,
    )
    fig.suptitle(
        "Fig. 1c: worst-case disturbance amplification across the uncertain plant family",
        fontsize=10,
    )
    fig.tight_layout()
    return _save(fig, path, [rrob["run"]])


# ----------------------------------------------------------------------------------- reproduce
def _quick_overrides(name: str) -> list[str]:
    """Reduced budgets: a coarser bank (17 frequencies; window 32 = 2·16 whole periods), fewer
    iterations. Still end to end; numbers are not the full-budget ones."""
    if name == "di_h2":
        return ["train.iterations=15", "disturbance.n_frequencies=17", "objective.horizon=132"]
    if name == "di_hinf":
        return ["train.iterations=15", "disturbance.n_frequencies=17", "objective.horizon=232"]
    if name == "di_robust_hinf":
        return [
            "train.iterations=15",
            "disturbance.n_frequencies=17",
            "objective.horizon=232",
            "train.plants=2",
        ]
    if name == "di_entropic":
        return ["train.iterations=15", "train.rollouts=8"]
    return []


def _monotone(avg, worst) -> bool:
    """Average-case cost non-decreasing and worst-case cost non-increasing along increasing β."""
    return bool(np.all(np.diff(avg) >= 0) and np.all(np.diff(worst) <= 0))


def _rel(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b)) / np.abs(np.asarray(b))))


def reproduce(ctx) -> dict:
    q = ctx.quick
    ov = (lambda n: _quick_overrides(n)) if q else (lambda n: [])
    figdir = ctx.out_dir / "figures"
    claims: list[dict] = []

    run_h2 = ctx.train("di_h2.yaml", ov("di_h2"))
    run_inf = ctx.train("di_hinf.yaml", ov("di_hinf"))
    ls_rob = ctx.load("di_robust_hinf.yaml", ov("di_robust_hinf"))
    s = plant_setting(ls_rob.spec)
    Qe, Re = loss_weights(ls_rob.spec)
    base = baselines(s, Qe, Re)
    base_json = _jsonable({k: v for k, v in base.items()})

    # ---- Fig. 1a
    r2 = analyse_run(run_h2, base_json)
    rinf = analyse_run(run_inf, base_json)
    K2 = base["K_H2"]
    h2_opt = base["nominal_K_H2"]["h2_norm"]
    e_K = _rel(r2["gain_K"], K2)
    e_h2 = r2["h2_norm"] / h2_opt - 1.0
    claims.append(
        {
            "claim": "H2-type objective recovers K_H2 (entries within a few %)",
            "paper": "Fig. 1a: approximates K_H2",
            "measured": f"K_θ = [{r2['gain_K'][0][0]:.4f}, {r2['gain_K'][0][1]:.4f}] vs K_H2 = [{K2[0, 0]:.4f}, {K2[0, 1]:.4f}]: max entry error {e_K * 100:.2f}%",
            "holds": bool(e_K <= 0.05),
        }
    )
    claims.append(
        {
            "claim": "learned H2-type gain: true H2 norm within 0.5% of the optimum",
            "paper": "Fig. 1a",
            "measured": f"‖T‖₂ = {r2['h2_norm']:.5f} vs {h2_opt:.5f} ({e_h2 * 100:+.3f}%); sampled √L = {r2['sampled_norm']:.5f} ({r2['sampled_vs_true_rel'] * 100:+.3f}% vs its true norm)",
            "holds": bool(abs(e_h2) <= 0.005),
        }
    )
    gmin = base["gamma_min"]
    e_inf = rinf["hinf_norm"] / gmin - 1.0
    Ki = base["K_Hinf"]
    claims.append(
        {
            "claim": "H∞-type objective: learned gain's true H∞ norm within 1% of γ_min",
            "paper": "Fig. 1a: approximates K_H∞",
            "measured": f"‖T‖∞ = {rinf['hinf_norm']:.5f} vs γ_min = {gmin:.5f} ({e_inf * 100:+.2f}%); K_θ = [{rinf['gain_K'][0][0]:.3f}, {rinf['gain_K'][0][1]:.3f}] vs K_H∞ = [{Ki[0, 0]:.3f}, {Ki[0, 1]:.3f}] (the optimum is flat); sampled √L = {rinf['sampled_norm']:.5f} ({rinf['sampled_vs_true_rel'] * 100:+.2f}% vs true)",
            "holds": bool(e_inf <= 0.01),
        }
    )
    figs = [fig_1a(r2, rinf, base, figdir / "fig1a_h2_hinf_gains.png")]

    # ---- Fig. 1b: the β sweep
    ls_ent = ctx.load("di_entropic.yaml", ov("di_entropic"))
    betas = (
        list(ls_ent.spec.sweep.values)
        if ls_ent.spec.sweep is not None
        else [ls_ent.spec.objective.over_plants.beta]
    )
    if q and len(betas) > 3:  # quick: the smallest, a middle and the largest β
        betas = sorted(betas)
        betas = [betas[0], betas[len(betas) // 2], betas[-1]]
    reps_b = []
    for beta in betas:
        run = ctx.train(
            "di_entropic.yaml",
            ov("di_entropic") + [f"objective.over_plants.beta={beta}"],
            label=f"di_entropic β={beta:g}",
        )
        reps_b.append(analyse_run(run, None, history=False))
    reps_b.sort(key=lambda r: r["beta"])
    se = plant_setting(ls_ent.spec)
    Qc, Rc = loss_weights(ls_ent.spec)
    Jref = quadratic_costs(
        K2,
        family_params(se["b_range"], se["c_range"]),
        se["dt"],
        Qc,
        Rc,
        second_moment(ls_ent.spec.initial_state),
    )
    figs.append(
        fig_1b(
            reps_b,
            figdir / "fig1b_entropic_pareto.png",
            {"mean": float(Jref.mean()), "max": float(Jref.max())},
        )
    )
    avg = [r["true_cost"]["mean"] for r in reps_b]
    worst = [r["true_cost"]["max"] for r in reps_b]
    mono = _monotone(avg, worst)
    avg_s = [r["sampled_cost"]["mean"] for r in reps_b]
    worst_s = [r["sampled_cost"]["max"] for r in reps_b]
    mono_s = _monotone(avg_s, worst_s)
    pts = "; ".join(
        f"β={r['beta']:g}: ({a:.3f}, {w:.3f})" for r, a, w in zip(reps_b, avg, worst, strict=True)
    )
    claims.append(
        {
            "claim": "entropic risk: average-case cost rises and worst-case cost falls monotonically in β (true costs over the family)",
            "paper": "Fig. 1b: β interpolates between average- and worst-case",
            "measured": f"(mean, max) of exact E[cost] over the {FAMILY_GRID}×{FAMILY_GRID} family: {pts}; on the sampled training objective: {'monotone' if mono_s else 'not monotone'}",
            "holds": bool(mono),
        }
    )

    # ---- Fig. 1c
    run_rob = ctx.train("di_robust_hinf.yaml", ov("di_robust_hinf"))
    rrob = analyse_run(run_rob, base_json)
    wc = {
        k: family_worst_hinf(base[f"K_{k}"], s["b_range"], s["c_range"], s["dt"], Qe, Re)
        for k in ("LMI", "Hinf", "H2")
    }
    for rep in (rrob,):
        rep["baselines_worst_case_hinf"] = wc
        from e2eqp_cli.runs import RunDir

        RunDir(rep["run"]).write_json(Path(rep["run"]) / "report.json", _jsonable(rep))
    figs.append(fig_1c(rrob, wc, base, figdir / "fig1c_worst_case_hinf.png", s, Qe, Re))
    learned, lmi = rrob["worst_case_hinf"]["value"], wc["LMI"]["value"]
    claims.append(
        {
            "claim": "max-max learned policy: true worst-case H∞ over the family ≤ the LMI gain's true worst case",
            "paper": "Fig. 1c: the learned policy minimizes the sampled value, the LMI a certified bound",
            "measured": f"learned {learned:.5f} vs LMI true {lmi:.5f} (certified {base['gamma_cert']:.5f}): "
            f"{(learned / lmi - 1) * 100:+.2f}%; nominal K_H∞ {wc['Hinf']['value']:.4f}, K_H2 {wc['H2']['value']:.4f}; "
            f"sampled √L = {rrob['sampled_norm']:.5f} ({rrob['sampled_vs_true_rel'] * 100:+.2f}% vs true)",
            "holds": bool(learned <= lmi),
        }
    )

    notes = _notes(ctx, r2, rinf, reps_b, rrob, wc, base)
    return {"figures": figs, "claims": claims, "notes": notes}


def _notes(ctx, r2, rinf, reps_b, rrob, wc, base) -> str:
    sc = reps_b[0]["sampled_cost"]
    lines = [
        "Policy: the unconstrained MPC QP (N = 10, nominal model; Q, R, P learned, log-diagonal), so "
        "u = −K_θ x exactly; K_θ is read off as −(u(e_i) − u(0)). Baselines: dlqr, game-Riccati bisection "
        "for γ_min, the common-Lyapunov LMI over the four vertices of b ∈ [0.7, 1.3], c ∈ [0, 0.5] "
        "(cvxpy + Clarabel). True norms are exact; worst cases over a "
        f"{FAMILY_GRID}×{FAMILY_GRID} grid of the family (vectorized sweep on {N_OMEGA} frequencies, the worst "
        "plants refined exactly with `hinf_norm`).",
        "Sampling: the bank is the paper's uniform grid ω_j = jπ/(M−1) on [0, π] (M = 64; 17 in quick mode). "
        "The rollout discards the transient (100 steps for H2, 200 for the H∞-type specs, whose gains have a "
        "slow pole |z| ≈ 0.966) and then keeps a window of 2(M−1) steps, which holds whole periods of every "
        "bank frequency, so each G_j is the steady-state squared gain at ω_j without window leakage. The "
        "family's worst frequencies (ω ≈ 0.06–0.08 at b = 0.7 and ω = π at b = 1.3, c = 0.5) lie on or within "
        "half a grid step of the bank; the robust spec trains on a 3×3 plant grid that includes the vertices.",
        f"Sampled vs true for the final gains: H2 √L {r2['sampled_norm']:.5f} vs ‖T‖₂ {r2['h2_norm']:.5f}; "
        f"H∞-type √L {rinf['sampled_norm']:.5f} vs ‖T‖∞ {rinf['hinf_norm']:.5f}; max-max √L {rrob['sampled_norm']:.5f} "
        f"vs true worst case {rrob['worst_case_hinf']['value']:.5f} (at b = {rrob['worst_case_hinf']['b']:.3f}, "
        f"c = {rrob['worst_case_hinf']['c']:.3f}, ω = {rrob['worst_case_hinf']['omega']:.3f}).",
        f"Entropic sweep: quadratic cost Σ xᵀx + u² over {sc['horizon_s']:g} s from {sc['initial_states']} fixed uniform "
        f"initial states in [−1, 1]², the same on each of the {sc['plants']} plants of the training grid "
        "(`initial_state.common`, so that the per-plant costs differ by the plant, not by the draw); the Pareto plot shows the exact expected infinite-horizon cost tr(P_K E[x₀x₀ᵀ]) "
        f"averaged and maximized over the {FAMILY_GRID}×{FAMILY_GRID} family, and the sampled training values "
        f"(lower: the fixed draws have tr Ê[x₀x₀ᵀ] = {np.trace(np.asarray(reps_b[0]['sampled_cost']['E_x0x0T_hat'])):.3f} "
        f"against tr E[x₀x₀ᵀ] = {np.trace(np.asarray(reps_b[0]['true_cost']['E_x0x0T'])):.3f}).",
        "Training runs with one torch thread (set for the duration of this experiment, then restored): the QPs "
        "are 10×10, and on the shared 2-core machine the default thread pool made a rollout step up to 10× slower.",
        "Each run directory holds report.json (gain_K, true H2/H∞ norms, worst case over the family where the "
        "spec has one, the gain history) and the figure of its panel under figures/.",
    ]
    if ctx.quick:
        lines.append(
            "Quick budget: 15 iterations, a 17-frequency bank, a 2×2 plant grid for the max-max spec, 8 initial "
            "states and three β values; the claims' tolerances need the full budget."
        )
    return "\n\n".join(lines)
