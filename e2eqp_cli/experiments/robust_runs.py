"""Reading a robust-experiment run: the learned gain K_θ read off the policy exactly, the θ
history from the metrics rows, the sampled training objective at θ, and the numbers a
double-integrator spec declares (dt, the family box, loss weights, E[x0 x0ᵀ])."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch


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
    from e2eqp_cli.assemble import load_trained

    return load_trained(run_dir)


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
    from e2eqp_cli.objective import batch_loss
    from e2eqp_cli.sampling import rollouts_per_plant, sample_batch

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
