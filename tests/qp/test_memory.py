"""The autograd graph of a rollout's QP solves is freed after training (no reference cycle
through the autograd ctx that Python's gc cannot break)."""

import gc
from pathlib import Path

from e2eqp_cli.config import load_spec
from e2eqp_cli.qp.layer import _State
from e2eqp_cli.train import run_training

SPEC = Path(__file__).resolve().parents[1] / "assets" / "di_mpc.yaml"


def _live_states() -> int:
    gc.collect()
    return sum(1 for o in gc.get_objects() if isinstance(o, _State))


def test_training_leaves_no_qp_state_alive(tmp_path):
    before = _live_states()
    run_training(load_spec(SPEC, ["train.iterations=2", "objective.horizon=8", "log.rollouts=0"]), tmp_path)
    assert _live_states() == before
