"""The evaluation fleet as a sequence of seeded shards: a fleet of one shard is the single-batch
fleet; each shard is an independent seeded batch; the statistics, the metrics' summaries and the
worst-k rollouts are those of the whole gathered fleet, whatever order the shards come back in
(fast); the same numbers from Ray tasks on a real two-node cluster (slow)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from e2eqp_cli.assemble import build_experiment
from e2eqp_cli.config import load_spec
from e2eqp_cli.evaluate import (
    _Merger,
    evaluate_experiment,
    evaluate_fleet,
    evaluate_shard,
    run_evaluation,
    shard_ranges,
    shard_seed,
    stats,
    worst_order,
)
from e2eqp_cli.metrics import get_metric

ROOT = Path(__file__).resolve().parents[2]
LANDER = ROOT / "specs" / "lander_nominal.yaml"
SHORT = ["eval.horizon=125"]  # most of the fleet touches down by 12.5 s


@pytest.fixture(scope="module")
def lander():
    torch.set_default_dtype(torch.float64)
    return build_experiment(load_spec(LANDER, SHORT))


def test_shard_ranges_hold_whole_plants():
    assert shard_ranges(40, 1, 15) == [(0, 15), (15, 30), (30, 40)]
    assert shard_ranges(10, 1, 10_000) == [(0, 10)]
    assert shard_ranges(8 * 64, 64, 150) == [(a, a + 128) for a in range(0, 512, 128)]  # 2 banks of 64 per shard
    assert shard_ranges(128, 64, 10) == [(0, 64), (64, 128)]  # never less than one plant
    assert shard_seed(7, 0) == 7 and len({shard_seed(7, k) for k in range(1, 50)}) == 49


def test_a_fleet_of_one_shard_is_the_single_batch_fleet(lander):
    seed = lander.spec.eval.seed
    fr = evaluate_fleet(lander, fleet=24, seed=seed, worst=2)
    traj, J, batch = evaluate_experiment(lander, fleet=24, seed=seed)
    per, summary = get_metric("landing").fn(lander, traj, lander.spec)
    assert fr.shards == 1
    assert np.array_equal(fr.per["J"], J.numpy())
    assert np.array_equal(fr.per["landing_error"], per["landing_error"])
    assert np.array_equal(fr.x0, batch.x0.numpy())
    assert fr.summaries["landing"] == summary


def test_shards_are_seeded_batches_merged_exactly(lander):
    seed = lander.spec.eval.seed
    fr = evaluate_fleet(lander, fleet=40, seed=seed, shard=15, worst=3)
    assert fr.shards == 3
    # the reference: each shard an independent single-batch fleet of its own seed, concatenated
    refs = [evaluate_experiment(lander, fleet=b - a, seed=shard_seed(seed, k)) for k, (a, b) in enumerate(shard_ranges(40, 1, 15))]
    J = np.concatenate([r[1].numpy() for r in refs])
    err = np.concatenate([get_metric("landing").fn(lander, r[0], lander.spec)[0]["landing_error"] for r in refs])
    assert np.array_equal(fr.per["J"], J)
    assert np.array_equal(fr.per["landing_error"], err)
    assert np.array_equal(fr.params["slosh_length"], np.concatenate([r[2].p["slosh_length"].numpy() for r in refs]))
    # quantiles of the whole fleet, not of shards
    st = stats(fr.per["landing_error"])
    assert st["p95"] == np.percentile(err, 95) and st["median"] == np.median(err) and st["max"] == err.max()
    shard_p95 = np.mean([np.percentile(err[a:b], 95) for a, b in shard_ranges(40, 1, 15)])
    assert st["p95"] != shard_p95
    # the landing summary over the gathered fleet: fractions and the worst vehicle's global index
    radii = lander.spec.eval.radii
    for r in radii:
        assert fr.summaries["landing"][f"fraction_within_{r:g}m"] == float(np.mean(err <= r))
    assert fr.summaries["landing"]["worst_vehicle"] == int(np.argmax(err))
    # the worst 3 rollouts of the whole fleet, worst first, with their own trajectories
    order = worst_order(J, 3)
    assert list(fr.worst["vehicle"]) == list(order)
    xs = torch.cat([r[0].x for r in refs], dim=1)
    assert torch.equal(fr.worst["traj"].x, xs[:, torch.as_tensor(order)])
    assert torch.equal(fr.worst["traj"].p["slosh_length"], torch.as_tensor(fr.params["slosh_length"][order]))


def test_the_merge_does_not_depend_on_the_order_shards_finish(lander):
    seed = lander.spec.eval.seed
    ranges = shard_ranges(40, 1, 15)
    shards = [evaluate_shard(lander, seed=seed, k=k, start=a, stop=b, worst=3) for k, (a, b) in enumerate(ranges)]
    fwd, rev = _Merger(40, 3), _Merger(40, 3)
    for s in shards:
        fwd.add(s)
    for s in reversed(shards):
        rev.add(s)
    for k in fwd.per:
        assert np.array_equal(fwd.per[k], rev.per[k], equal_nan=True), k
    assert list(fwd.cand["vehicle"]) == list(rev.cand["vehicle"])
    assert torch.equal(fwd.cand["traj"].x, rev.cand["traj"].x)


def test_every_builtin_metric_summary_matches_its_metric(lander):
    """The summary a metric registers for sharded fleets equals the metric's own on one batch."""
    traj, _, _ = evaluate_experiment(lander, fleet=30, seed=3)
    per, summary = get_metric("landing").fn(lander, traj, lander.spec)
    assert get_metric("landing").summary(per, lander.spec) == summary
    cp = build_experiment(load_spec(ROOT / "specs" / "cartpole_projection.yaml", ["eval.horizon=40"]))
    traj, _, _ = evaluate_experiment(cp, fleet=12, seed=3)
    per, summary = get_metric("cartpole_upright").fn(cp, traj, cp.spec)
    assert get_metric("cartpole_upright").summary(per, cp.spec) == summary
    rng = np.random.default_rng(0)
    t = np.where(rng.random(50) < 0.3, np.nan, rng.random(50))
    assert get_metric("tracking").summary({"time_to_10cm": t}, None) == {"fraction_settled_10cm": float(np.isfinite(t).mean())}
    ret = rng.normal(size=50)
    s = get_metric("return").summary({"return": ret}, None)
    assert s["return_p05"] == float(np.percentile(ret, 5)) and s["episodes"] == 50


def test_eval_cli_shards_and_names_the_decomposition(tmp_path):
    from typer.testing import CliRunner

    from e2eqp_cli.cli import app

    res = CliRunner().invoke(app, ["eval", str(LANDER), "--untrained", "--fleet", "40", "--shard", "15", "--out", str(tmp_path),
                                   *sum((["--set", s] for s in SHORT), [])])
    assert res.exit_code == 0, res.output
    ev = next((tmp_path / "lander_nominal").glob("eval-untrained-fleet40-seed2024-*-shard15.json"))
    d = json.loads(ev.read_text())
    assert d["shards"]["count"] == 3 and d["shards"]["size"] == 15 and d["fleet"] == 40
    from e2eqp_cli.compare import read_per_vehicle

    v = read_per_vehicle(ev.with_suffix(".csv"))
    assert list(v["vehicle"]) == list(range(40))
    assert [r["vehicle"] for r in d["mcap_rollouts"]] == list(worst_order(v["J"], len(d["mcap_rollouts"])))
    assert d["metrics"]["landing_error"]["p99"] == np.percentile(v["landing_error"], 99)
    bad = CliRunner().invoke(app, ["eval", str(LANDER), "--untrained", "--shard", "0", "--out", str(tmp_path)])
    assert bad.exit_code == 2


@pytest.mark.slow
def test_sharded_eval_on_a_two_node_ray_cluster_equals_the_local_one(tmp_path):
    pytest.importorskip("ray")
    import ray
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    try:
        ov = [*SHORT, "log.rollouts=3"]
        here = run_evaluation(LANDER, tmp_path / "here", overrides=ov, fleet=60, untrained=True, shard=10)
        there = run_evaluation(LANDER, tmp_path / "ray", overrides=ov, fleet=60, untrained=True, shard=10,
                               address=cluster.address)
    finally:
        ray.shutdown()
        cluster.shutdown()
    a, b = here.summary, there.summary
    assert b["shards"]["count"] == 6 and b["shards"]["nodes"] == 2, "the shards ran on both nodes"
    assert a["metrics"] == b["metrics"] and a["experiment"] == b["experiment"]
    assert a["mcap_rollouts"] == b["mcap_rollouts"]
    assert Path(a["per_vehicle"]).read_text() == Path(b["per_vehicle"]).read_text()
    for k in here.per_rollout:
        assert np.array_equal(here.per_rollout[k], there.per_rollout[k], equal_nan=True), k
