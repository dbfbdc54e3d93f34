"""One contract over every registered QP structure (Gymnasium's env checker is the model): its
spec model is named `*Spec` and tagged with its name, it builds from a spec on the double
integrator, maps a batch of observations to finite inputs of the right shape (a batch of one
keeps its dimension), deterministically, and a rollout's loss gives every learned parameter a
finite gradient. A structure registered elsewhere passes `example=` at registration or is listed
here."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from e2eqp_cli.assemble import build_experiment
from e2eqp_cli.config import load_spec
from e2eqp_cli.objective import batch_loss
from e2eqp_cli.policies import STRUCTURES
from e2eqp_cli.sampling import sample_batch

ASSETS = Path(__file__).resolve().parents[1] / "assets"

EXAMPLES = {
    "projection": ({"structure": "projection", "hidden": 4}, {}),
    "mlp": ({"structure": "mlp", "hidden": 4}, {}),
    "mpc": ({"structure": "mpc", "horizon": 4, "input_bounds": {"lo": [-1.0], "hi": [1.0]}}, {}),
    "linear_gain": ({"structure": "linear_gain", "K": "lqr"}, {}),
    "deepc": ({"structure": "deepc", "T_ini": 2, "horizon": 3, "data": {"length": 40}}, {"kind": "history", "T_ini": 2}),
    "cvxpy": ({"structure": "cvxpy", "problem": "qp_problems.py:di_box", "theta": ["p"], "observation": ["x"]}, {}),
}


def _example(name: str):
    kind = STRUCTURES[name]
    ex = getattr(kind, "example", None) or EXAMPLES.get(name)
    assert ex is not None, f"structure `{name}` has no contract example (pass example= to register_structure)"
    return ex


def _spec_text(policy: dict, estimator: dict) -> str:
    import yaml

    return yaml.safe_dump({
        "name": "contract", "plant": {"kind": "double_integrator", "params": {"dt": 0.1}},
        "initial_state": {"states": {"position": {"uniform": [-1.0, 1.0]}, "velocity": {"uniform": [-0.5, 0.5]}}},
        "policy": policy, "estimator": estimator or {"kind": "none"},
        "objective": {"horizon": 6, "loss": {"kind": "quadratic", "Q": 1.0, "R": 0.1}},
        "train": {"rollouts": 3},
    })


@pytest.mark.parametrize("name", sorted(STRUCTURES))
def test_structure_contract(name, tmp_path):
    kind = STRUCTURES[name]
    assert kind.spec.__name__.endswith("Spec"), kind.spec.__name__
    assert kind.spec.model_fields["structure"].annotation.__args__ == (name,)
    policy, estimator = _example(name)
    (tmp_path / "qp_problems.py").write_text((ASSETS / "qp_problems.py").read_text())
    spec_file = tmp_path / "contract.yaml"
    spec_file.write_text(_spec_text(policy, estimator))
    ls = load_spec(spec_file)
    exp = build_experiment(ls)
    pol = exp.policy
    assert pol.structure == name
    gen = torch.Generator().manual_seed(0)
    batch = sample_batch(ls.spec, exp.plant, n_plants=1, n_rollouts=3, T=6, gen=gen)
    L, J, traj, n_bad = batch_loss(exp, batch, 6)
    assert traj.u.shape == (6, 3, exp.plant.nu) and bool(torch.isfinite(traj.u).all()) and n_bad == 0
    L2, *_ = batch_loss(exp, batch, 6)
    assert float(L.detach()) == float(L2.detach()), "deterministic"
    obs = exp.estimator.observe(exp.estimator.init(batch.x0[:1], exp.plant.output(batch.x0[:1])), batch.x0[:1])
    u1, _ = pol(obs)
    assert u1.shape == (1, exp.plant.nu), "a batch of one keeps its batch dimension"
    params = exp.parameters()
    if params:
        grads = torch.autograd.grad(L, list(params.values()), allow_unused=True)
        for k, g in zip(params, grads):
            assert g is not None and bool(torch.isfinite(g).all()), k
    model = pol.prediction_model()
    if model is not None:
        n = model.A.shape[0]
        assert model.B.shape == (n, exp.plant.nu) and model.E.shape[0] == n and len(model.state_idx) == n
