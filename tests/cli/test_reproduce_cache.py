"""`reproduce` reuses a trained stage only for the same resolved spec and the same code."""

import e2eqp_cli.reproduce as R


def test_cached_stage_is_reused_only_for_the_same_spec_and_code(tmp_path):
    logs = []
    ctx = R.Context(out_dir=tmp_path, quick=True, force=False, log=logs.append)
    over = ["train.iterations=1", "train.rollouts=4", "objective.horizon=5", "objective.loss.discard=0"]  # discard < horizon (validated)
    first = ctx.train("di_h2.yaml", over)
    assert ctx.train("di_h2.yaml", over) == first
    assert any("reusing" in m for m in logs)
    # another spec value: a new run
    other = ctx.train("di_h2.yaml", over + ["train.lr=0.01"])
    assert other != first
    # the same spec under different code: a new run, never the old one
    third = R.Context(out_dir=tmp_path, quick=True, force=False, log=logs.append, fingerprint="0" * 16).train("di_h2.yaml", over)
    assert third not in (first, other)
    # --force always retrains
    forced = R.Context(out_dir=tmp_path, quick=True, force=True, log=logs.append).train("di_h2.yaml", over)
    assert forced not in (first, other, third)
