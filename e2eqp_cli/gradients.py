"""Gradient estimators for θ when the plant gives no derivatives (spec `train.gradient`).

The loss is the same as on the analytic path, L(θ) = ρ_p(ρ_w({J_ij(θ)})): K parameter vectors
θ_1..θ_K are rolled out on K copies of one batch (the same initial states, plant instances,
disturbances, noise and environment seeds: common random numbers), the per-rollout losses of
each copy are reduced by the spec's risk operators exactly as an analytic rollout's are (a CVaR
of black-box returns is a CVaR), and the K values of L give the estimate:

- antithetic ES (``es``): ε_k ~ N(0, I_d), θ±_k = θ ± σ ε_k,
      ĝ = Σ_k (s(L+_k) − s(L−_k)) ε_k / (2 σ n),
  with s the identity (an unbiased estimate of ∇ of the Gaussian smoothing of L; the antithetic
  difference is its own baseline), centred ranks, or losses divided by their standard deviation;
- SPSA (``spsa``): Δ_k uniform on {±1}^d, ĝ = Σ_k (L(θ + cΔ_k) − L(θ − cΔ_k)) Δ_k / (2 c n).

For a smooth L and small σ each antithetic term is ε_k ε_kᵀ ∇L + O(σ²), so
E‖ĝ‖² ≈ ‖∇L‖² (1 + (d + 1)/n) and the cosine between ĝ and ∇L is about (1 + (d + 1)/n)^(−1/2):
cos ≥ 0.9 needs n ≳ 4.3 (d + 1) pairs (tests/train/test_gradients.py measures it).

The QP policy is the same module: the population is evaluated in one batched rollout of K·B
members, and at every step the QP data of all K parameter vectors are stacked into one
`solve_qp` call (`PopulationPolicy`). θ is everything the spec learns: the policy's parameters
and the estimator's gains (each θ_k's observer runs on its own chunk: `PopulationEstimator`).
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass

import torch

from e2eqp_cli.errors import SpecError

Tensor = torch.Tensor


# ------------------------------------------------------------------------------- θ as a vector
def policy_parameters(exp) -> dict[str, torch.nn.Parameter]:
    """The perturbed θ: the learned parameters of the policy and of the estimator (e.g. a
    Luenberger observer's L_x, L_c), qualified names as `exp.parameters()`."""
    params = exp.parameters()
    if not params:
        raise SpecError(f"train.gradient: {exp.spec.train.gradient.kind}: nothing is learned (policy.learn, estimator.learn)")
    return params


def flat(params: dict[str, Tensor]) -> Tensor:
    return torch.cat([p.detach().reshape(-1) for p in params.values()])


def unflat(vec: Tensor, params: dict[str, Tensor]) -> dict[str, Tensor]:
    out, i = {}, 0
    for k, p in params.items():
        n = p.numel()
        out[k] = vec[i:i + n].reshape(p.shape).to(p)
        i += n
    return out


@contextlib.contextmanager
def _restoring(params: list[torch.nn.Parameter], policy):
    """θ (and the policy's rollout scope) as they were, whatever happens inside."""
    saved = [p.detach().clone() for p in params]
    try:
        yield
    finally:
        with torch.no_grad():
            for p, s in zip(params, saved):
                p.copy_(s)
        if hasattr(policy, "scoped"):
            policy._scope = None


# ------------------------------------------------------------------------------- population
def _stack(datas: list, field_: str, batch_ndim: int):
    """Concatenate one QPData field over the K chunks; a tensor every chunk shares stays shared."""
    vals = [getattr(d, field_) for d in datas]
    if vals[0] is None:
        return None
    if all(v is vals[0] for v in vals) and vals[0].dim() == batch_ndim - 1:
        return vals[0]
    Ms = [d.q.shape[0] for d in datas]
    return torch.cat([v.expand(m, *v.shape[-(batch_ndim - 1):]) if v.dim() == batch_ndim - 1 else v
                      for v, m in zip(vals, Ms)], dim=0)


class PopulationPolicy(torch.nn.Module):
    """K parameter vectors of one policy acting on K consecutive chunks of B observations.

    ``forward(obs (K·B, n_obs)) -> (u (K·B, nu), QPInfo | None)``. For a QP policy every chunk's
    QP is built with its θ_k and all K·B QPs are solved by one `solve_qp` call; a policy that
    is not a QP (or overrides `forward`) is called once per chunk. θ-only terms a structure
    computes once per rollout (`Policy.rollout_scope`) are kept per θ_k.
    """

    def __init__(self, policy, params: dict[str, torch.nn.Parameter], thetas: Tensor, B: int):
        super().__init__()
        from e2eqp_cli.policies.base import QPPolicy

        self.policy = policy
        self.plist = list(params.values())
        self.thetas = [unflat(t, params) for t in thetas]
        self.K, self.B = thetas.shape[0], B
        self.batched_qp = isinstance(policy, QPPolicy) and type(policy).forward is QPPolicy.forward
        self._scopes = [None] * self.K

    def _load(self, k: int) -> None:
        with torch.no_grad():
            for p, v in zip(self.plist, self.thetas[k].values()):
                p.copy_(v)
        if hasattr(self.policy, "scoped"):  # the θ_k-only terms cached for this member's rollout
            if self._scopes[k] is None:
                self._scopes[k] = {}
            self.policy._scope = self._scopes[k]

    def _chunks(self, obs: Tensor) -> list[Tensor]:
        if obs.shape[0] != self.K * self.B:
            from e2eqp_cli.errors import ShapeError

            raise ShapeError(f"population obs: expected {self.K}×{self.B} rows, got {obs.shape[0]}")
        return list(obs.split(self.B))

    def forward(self, obs: Tensor, warm_start=None):
        chunks = self._chunks(obs)
        if not self.batched_qp:
            us = []
            for k, o in enumerate(chunks):
                self._load(k)
                us.append(self.policy(o)[0])
            return torch.cat(us), None
        from e2eqp_cli.policies.base import QPData
        from e2eqp_cli.qp import solve_qp

        datas = []
        for k, o in enumerate(chunks):
            self._load(k)
            datas.append(self.policy.build(self.policy.check_obs(o)))
        d = QPData(
            H=_stack(datas, "H", 3), q=torch.cat([x.q for x in datas]), G=_stack(datas, "G", 3),
            h=_stack(datas, "h", 2), E=_stack(datas, "E", 3), b=_stack(datas, "b", 2),
        )
        opts = getattr(self.policy, "solver_options", None) or {}
        z, info = solve_qp(*d.as_args(), warm_start=warm_start, return_info=True, **opts)
        us = []
        for k, zk in enumerate(z.split(self.B)):
            self._load(k)
            us.append(self.policy.readout(zk))
        return torch.cat(us), info

    def next_warm_start(self, info):
        return self.policy.next_warm_start(info)

    def fallback_input(self, M: int) -> Tensor:
        if hasattr(self.policy, "fallback_input"):
            return self.policy.fallback_input(M)
        u_op = getattr(self.policy, "u_op", None)
        return torch.zeros(M, self.policy.nu) if u_op is None else torch.as_tensor(u_op).expand(M, -1)


def _split(state, K: int) -> list:
    """A state (a tensor, or a tuple/list of tensors, batch first) as K chunks."""
    if isinstance(state, Tensor):
        return list(state.chunk(K))
    parts = [_split(s, K) for s in state]
    return [type(state)(p[k] for p in parts) for k in range(K)]


def _cat(chunks: list):
    if isinstance(chunks[0], Tensor):
        return torch.cat(chunks)
    return type(chunks[0])(_cat([c[i] for c in chunks]) for i in range(len(chunks[0])))


class PopulationEstimator:
    """The estimator of a population rollout when it learns gains: member chunk k runs with θ_k's
    gains (loaded by the population policy), so every θ_k is its own closed loop."""

    def __init__(self, estimator, pop: PopulationPolicy):
        self.estimator, self.pop = estimator, pop
        self.obs_kind = getattr(estimator, "obs_kind", "state")

    def __getattr__(self, name):  # noise level, kind, ... as the wrapped estimator's
        return getattr(self.estimator, name)

    def _each(self, fn, *args, **kw):
        K = self.pop.K
        sp = [_split(a, K) for a in args]
        kp = {k: _split(v, K) for k, v in kw.items()}
        out = []
        for k in range(K):
            self.pop._load(k)
            out.append(fn(*(a[k] for a in sp), **{n: v[k] for n, v in kp.items()}))
        return _cat(out)

    def init(self, x0, y0):
        return self._each(self.estimator.init, x0, y0)

    def observe(self, state, x):
        return self._each(self.estimator.observe, state, x)

    def update(self, state, *, y, u, y_next, x_next):
        return self._each(self.estimator.update, state, y=y, u=u, y_next=y_next, x_next=x_next)


def repeat_batch(batch, K: int):
    """K copies of a batch, chunk-major (member k·B + b is copy k of rollout b)."""
    def rep(t, dim):
        return t.repeat(*([1] * dim), K, *([1] * (t.dim() - dim - 1)))

    changes = {"x0": rep(batch.x0, 0), "p": {k: v.repeat(K) for k, v in batch.p.items()},
               "w": rep(batch.w, 1), "v": rep(batch.v, 1), "n_plants": batch.n_plants * K}
    if batch.omega is not None:
        changes["omega"] = batch.omega.repeat(K)
    if getattr(batch, "seeds", None) is not None:
        changes["seeds"] = batch.seeds.repeat(K)
    return dataclasses.replace(batch, **changes)


def slice_trajectory(traj, k: int, B: int):
    """Chunk k (B members) of a population trajectory."""
    sl = slice(k * B, (k + 1) * B)
    out = {}
    for f in dataclasses.fields(traj):
        v = getattr(traj, f.name)
        if not isinstance(v, Tensor):
            out[f.name] = v
        elif f.name == "failed":
            out[f.name] = v[sl]
        else:
            out[f.name] = v[:, sl]
    return type(traj)(**out)


@dataclass
class PopulationResult:
    L: Tensor  # (K,) risk-reduced loss of each θ_k
    J: Tensor  # (K, B) per-rollout losses (failed rollouts as reported, not masked)
    n_failed: Tensor  # (K,) failed rollouts per θ_k
    traj: object  # the population trajectory (K·B members)
    qp_failures: int


def population_losses(exp, thetas: Tensor, batch, T: int, params: dict | None = None) -> PopulationResult:
    """L(θ_k) for k = 1..K on common random numbers, without gradients.

    Args:
        exp: the experiment (plant, policy, estimator, loss, spec's risk operators).
        thetas: (K, d) parameter vectors in the order of `policy_parameters(exp)`.
        batch: one batch of B rollouts (n_plants × n_rollouts), shared by every θ_k.
        T: rollout horizon.
    """
    from e2eqp_cli.risk import nested
    from e2eqp_cli.rollout import finite_or_masked, rollout

    params = params if params is not None else policy_parameters(exp)
    K, B = thetas.shape[0], batch.size
    pop = PopulationPolicy(exp.policy, params, thetas, B)
    est = PopulationEstimator(exp.estimator, pop) if any(k.startswith("estimator.") for k in params) else exp.estimator
    pbatch = repeat_batch(batch, K)
    with torch.no_grad(), _restoring(list(params.values()), exp.policy):
        traj = rollout(exp.plant, pop, est, pbatch, T)
        J = exp.loss(traj).reshape(K, B)
        failed = traj.failed.reshape(K, B)
        obj = exp.spec.objective
        Ls, nbad = [], []
        for k in range(K):
            Jm, n_bad = finite_or_masked(J[k], failed[k])
            Ls.append(nested(Jm.reshape(batch.n_plants, batch.n_rollouts), obj.over_disturbances, obj.over_plants))
            nbad.append(n_bad)
    return PopulationResult(L=torch.stack(Ls), J=J, n_failed=torch.tensor(nbad), traj=traj, qp_failures=traj.qp_failures)


# ------------------------------------------------------------------------------- estimators
def shape_losses(L: Tensor, shaping: str) -> Tensor:
    """s(L) for ES: identity, centred ranks in [−0.5, 0.5] (ties share their mean rank), or L/std."""
    if shaping == "none":
        return L
    if shaping == "normalize":
        sd = L.std()
        return L / sd if float(sd) > 0 else torch.zeros_like(L)
    n = L.numel()
    if n < 2:
        return torch.zeros_like(L)
    ranks = torch.empty_like(L)
    order = torch.argsort(L, stable=True)
    ranks[order] = torch.arange(n, dtype=L.dtype)
    for v in torch.unique(L):  # ties: the mean of their ranks (deterministic, order-free)
        m = L == v
        if int(m.sum()) > 1:
            ranks[m] = ranks[m].mean()
    return ranks / (n - 1) - 0.5


@dataclass
class GradientEstimate:
    """ĝ per parameter name, with L, J and the trajectory at the centre θ (for the training log)."""

    grads: dict[str, Tensor]
    L: Tensor
    J: Tensor
    traj: object
    n_failed: int
    metrics: dict


def estimate_gradient(exp, batch, T: int, gen: torch.Generator, cfg=None) -> GradientEstimate:
    """ĝ of L at the current θ from 2n perturbed evaluations (plus the centre, for the log).

    Perturbations are drawn from `gen` (the training generator, whose state a checkpoint keeps),
    so the same spec and seed give the same estimate, and `--resume` continues the sequence.
    """
    cfg = cfg if cfg is not None else exp.spec.train.gradient
    params = policy_parameters(exp)
    theta = flat(params)
    d, n = theta.numel(), cfg.pairs
    dtype = theta.dtype
    if cfg.kind == "es":
        eps = torch.randn(n, d, generator=gen, dtype=torch.float64).to(dtype)
        step = cfg.sigma
    elif cfg.kind == "spsa":
        eps = (2.0 * torch.randint(0, 2, (n, d), generator=gen) - 1.0).to(dtype)
        step = cfg.c
    else:
        raise SpecError(f"train.gradient.kind: `{cfg.kind}` is not an estimator; allowed: es, spsa")
    thetas = torch.cat([theta[None], theta + step * eps, theta - step * eps])
    res = population_losses(exp, thetas, batch, T, params)
    Lc, Lp, Lm = res.L[0], res.L[1:n + 1], res.L[n + 1:]
    if cfg.kind == "es":
        s = shape_losses(torch.cat([Lp, Lm]), cfg.shaping)
        sp, sm = s[:n], s[n:]
    else:
        sp, sm = Lp, Lm
    # a pair with a non-finite loss (every rollout of a θ failed) is left out; with none left the
    # estimate is NaN and the trainer skips the step as it does a non-finite analytic gradient
    finite = torch.isfinite(sp) & torch.isfinite(sm)
    diff = torch.where(finite, sp - sm, torch.zeros_like(sp))
    n_ok = int(finite.sum())
    g = (diff[:, None] * eps).sum(0) / (2.0 * step * n_ok) if n_ok else torch.full((d,), float("nan"), dtype=dtype)
    B = batch.size
    metrics = {
        "sim_steps": int(thetas.shape[0] * B * T),
        "L_perturbed_min": float(res.L[1:].min()), "L_perturbed_max": float(res.L[1:].max()),
        "qp_failures_population": res.qp_failures,
    }
    return GradientEstimate(
        grads=unflat(g, params), L=Lc, J=res.J[0], traj=slice_trajectory(res.traj, 0, B),
        n_failed=int(res.n_failed[0]), metrics=metrics,
    )


__all__ = [
    "PopulationPolicy", "PopulationEstimator", "population_losses", "estimate_gradient", "GradientEstimate", "shape_losses",
    "policy_parameters", "repeat_batch", "slice_trajectory", "flat", "unflat",
]
