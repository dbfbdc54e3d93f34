"""Risk operators against direct numpy computations, their limits, and gradcheck."""

import numpy as np
import pytest
import torch

from e2eqp_cli import risk
from e2eqp_cli.objective import gain_ratio

J = np.array([0.3, 1.7, 0.9, 2.4, 0.1, 1.2, 3.3, 0.8])


def RiskOp(kind: str = "mean", **kw):
    """The registered spec model of a risk operator."""
    return risk.RISKS[kind].spec(kind=kind, **kw)



def test_mean_max():
    t = torch.tensor(J)
    assert float(risk.mean(t)) == pytest.approx(J.mean(), rel=1e-15)
    assert float(risk.maximum(t)) == J.max()


@pytest.mark.parametrize("beta", [1e-3, 0.5, 2.0, 40.0])
def test_entropic_matches_numpy(beta):
    direct = np.log(np.mean(np.exp(beta * J))) / beta
    assert float(risk.entropic(torch.tensor(J), beta)) == pytest.approx(direct, rel=1e-12)


def test_entropic_tiny_beta_is_free_of_cancellation():
    # the direct formula loses ~1e-16/β to cancellation; the cumulant expansion is exact to O(β²)
    beta = 1e-9
    expansion = J.mean() + 0.5 * beta * J.var()
    assert float(risk.entropic(torch.tensor(J), beta)) == pytest.approx(expansion, rel=1e-14)


def test_entropic_limits():
    t = torch.tensor(J)
    assert float(risk.entropic(t, 1e-12)) == pytest.approx(J.mean(), rel=1e-10)
    big = float(risk.entropic(t, 1e4))
    assert big == pytest.approx(J.max() - np.log(len(J)) / 1e4, rel=1e-12)
    assert abs(big - J.max()) < 1e-3
    vals = [float(risk.entropic(t, b)) for b in (0.01, 0.1, 1, 10)]
    assert all(a < b for a, b in zip(vals, vals[1:])), "entropic risk is increasing in beta"


@pytest.mark.parametrize("alpha", [1.0, 0.5, 0.25, 0.2, 0.125])
def test_cvar(alpha):
    s = np.sort(J)[::-1]
    n = len(J)
    k = alpha * n
    w = np.clip(k - np.arange(n), 0, 1) / k
    assert float(risk.cvar(torch.tensor(J), alpha)) == pytest.approx((s * w).sum(), rel=1e-14)
    if alpha == 1.0:
        assert float(risk.cvar(torch.tensor(J), alpha)) == pytest.approx(J.mean())
    if alpha == 0.125:
        assert float(risk.cvar(torch.tensor(J), alpha)) == pytest.approx(J.max())


def test_trapezoid_mean():
    w = np.ones(len(J))
    w[0] = w[-1] = 0.5
    assert float(risk.trapezoid_mean(torch.tensor(J))) == pytest.approx((w * J).sum() / w.sum(), rel=1e-14)
    x = np.linspace(0, np.pi, 101)
    f = np.sin(x) ** 2
    assert float(risk.trapezoid_mean(torch.tensor(f))) == pytest.approx(np.trapezoid(f, x) / np.pi, rel=1e-12)


def test_nested_two_knob():
    Jg = torch.tensor(J.reshape(2, 4))
    L = risk.nested(Jg, RiskOp(kind="max"), RiskOp(kind="entropic", beta=0.7))
    inner = J.reshape(2, 4).max(1)
    assert float(L) == pytest.approx(np.log(np.mean(np.exp(0.7 * inner))) / 0.7, rel=1e-12)
    with pytest.raises(ValueError, match=r"nested risk: J must be \(n_plants, n_rollouts\), got \(8,\)"):
        risk.nested(torch.tensor(J), RiskOp(), RiskOp())


@pytest.mark.parametrize("op", [RiskOp(kind="mean"), RiskOp(kind="entropic", beta=0.3), RiskOp(kind="entropic", beta=1e-7),
                                RiskOp(kind="cvar", alpha=0.3), RiskOp(kind="trapezoid_mean"), RiskOp(kind="max")])
def test_gradcheck(op):
    t = torch.tensor(J, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: risk.apply(op, x), (t,))


def test_gain_ratio():
    e = torch.randn(50, 3, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    w = torch.randn(50, 3, 1, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    G = gain_ratio(e, w, discard=10)
    ref = (e[10:] ** 2).sum((0, 2)) / (w[10:] ** 2).sum((0, 2))
    assert torch.allclose(G, ref, rtol=1e-14)


def test_bad_parameters():
    with pytest.raises(ValueError, match="entropic risk: beta must be > 0"):
        risk.entropic(torch.tensor(J), 0.0)
    with pytest.raises(ValueError, match=r"cvar: alpha must be in \(0, 1\]"):
        risk.cvar(torch.tensor(J), 1.5)
