"""`e2eqp eval`: --seed draws the fleet, --untrained evaluates the initial policy, evaluations never
overwrite each other, the title says which policy of which run, frequency-bank disturbances of
the evaluation itself."""

from __future__ import annotations

import json

import numpy as np
from cli_helpers import MPC, SPEC, invoke


def _evals(folder):
    return sorted(p.name for p in folder.glob("eval-*.json"))


def _J(path):
    return json.loads(path.read_text())["metrics"]["J"]


def test_seed_draws_the_fleet_and_equals_set_eval_seed(run_copy):
    a = invoke("eval", run_copy, "--fleet", "20", "--seed", "7")
    assert a.exit_code == 0, a.output
    b = invoke("eval", run_copy, "--fleet", "20")
    assert b.exit_code == 0, b.output
    ja = json.loads((run_copy / "eval-trained-fleet20-seed7.json").read_text())
    jb = json.loads((run_copy / "eval-trained-fleet20-seed12345.json").read_text())
    assert ja["seed"] == 7 and jb["seed"] == 12345
    assert ja["metrics"]["J"]["mean"] != jb["metrics"]["J"]["mean"]  # another fleet
    # the same fleet as --set eval.seed=7 (not the training seed)
    c = invoke("eval", run_copy, "--fleet", "20", "--set", "eval.seed=7")
    assert c.exit_code == 0, c.output
    hashed = [p for p in run_copy.glob("eval-trained-fleet20-seed7*.json")]
    assert {json.loads(p.read_text())["metrics"]["J"]["mean"] for p in hashed} == {ja["metrics"]["J"]["mean"]}


def test_untrained_of_a_run_is_the_initial_policy(run_copy, tmp_path):
    res = invoke("eval", run_copy, "--fleet", "20", "--untrained")
    assert res.exit_code == 0, res.output
    assert "untrained (initial) policy of run" in res.output
    u = json.loads((run_copy / "eval-untrained-fleet20-seed12345.json").read_text())
    assert u["trained"] is False
    # the initial policy of the run's spec is the spec's untrained policy (same seed -> same weights)
    res = invoke("eval", SPEC, "--fleet", "20", "--untrained", "--out", tmp_path / "o")
    assert res.exit_code == 0, res.output
    s = json.loads((tmp_path / "o" / "di_projection" / "eval-untrained-fleet20-seed12345.json").read_text())
    assert s["metrics"]["J"] == u["metrics"]["J"]
    invoke("eval", run_copy, "--fleet", "20")
    t = json.loads((run_copy / "eval-trained-fleet20-seed12345.json").read_text())
    assert t["trained"] is True and t["metrics"]["J"]["mean"] != u["metrics"]["J"]["mean"]


def test_evaluations_never_overwrite_each_other(run_copy):
    for args in (["--fleet", "10"], ["--fleet", "12"], ["--fleet", "10", "--seed", "1"], ["--fleet", "10", "--untrained"],
                 ["--fleet", "10", "--set", "eval.horizon=5"]):
        res = invoke("eval", run_copy, *args)
        assert res.exit_code == 0, res.output
    names = _evals(run_copy)
    assert len(names) == 5, names
    assert "eval-trained-fleet10-seed12345.json" in names and "eval-untrained-fleet10-seed12345.json" in names
    horizons = {json.loads((run_copy / n).read_text())["horizon"] for n in names}
    assert horizons == {30, 5}


def test_title_names_the_policy_and_the_run(run_copy):
    res = invoke("eval", run_copy, "--fleet", "10")
    assert res.exit_code == 0
    assert f"trained policy of run {run_copy}" in res.output.replace("\n", "")


def test_a_spec_evaluates_its_newest_run(tmp_path):
    out = tmp_path / "runs"
    for seed in ("1", "2"):
        res = invoke("train", SPEC, "--out", out, "-q", "--set", "train.iterations=2", "--seed", seed)
        assert res.exit_code == 0, res.output
    old, new = sorted((out / "di_projection").iterdir())
    res = invoke("eval", SPEC, "--out", out, "--fleet", "16")
    assert res.exit_code == 0, res.output
    ev = json.loads(next(new.glob("eval-trained-*.json")).read_text())
    assert ev["run"] == str(new) and ev["trained"] is True
    assert not list(old.glob("eval-*.json"))
    # and it is that run's policy: evaluating the older run directly gives other numbers
    res = invoke("eval", old, "--fleet", "16")
    assert _J(next(old.glob("eval-trained-*.json"))) != ev["metrics"]["J"]


def test_spec_without_a_run_says_it_evaluates_the_untrained_policy(tmp_path):
    res = invoke("eval", SPEC, "--out", tmp_path, "--fleet", "8")
    assert res.exit_code == 0, res.output
    assert "no trained run of `di_projection`" in res.output and "untrained (initial) policy" in res.output
    ev = json.loads((tmp_path / "di_projection" / "eval-untrained-fleet8-seed12345.json").read_text())
    assert ev["trained"] is False


def test_eval_with_its_own_frequency_bank(tmp_path):
    bank = "eval.disturbance={kind: sinusoid_bank, n_frequencies: 7}"
    res = invoke("eval", SPEC, "--untrained", "--out", tmp_path, "--set", bank, "--fleet", "49")
    assert res.exit_code == 0, res.output
    ev = json.loads(next((tmp_path / "di_projection").glob("eval-untrained-fleet49-*.json")).read_text())
    assert ev["fleet"] == 49
    res = invoke("eval", SPEC, "--untrained", "--out", tmp_path, "--set", bank, "--fleet", "50")
    assert res.exit_code == 2
    assert "multiple of 7" in res.output and "49 or 56" in res.output and "Traceback" not in res.output


def test_validate_summary_counts_the_rollouts_that_run():
    from cli_helpers import ROOT

    res = invoke("validate", ROOT / "specs" / "di_h2.yaml")
    assert res.exit_code == 0, res.output
    import yaml

    spec = yaml.safe_load((ROOT / "specs" / "di_h2.yaml").read_text())
    n = spec["disturbance"]["n_frequencies"] * spec.get("train", {}).get("plants", 1)
    assert f"× {n} rollouts" in res.output
    res = invoke("validate", SPEC, "--set", "train.plants=3", "--set", "train.rollouts=5")
    assert "× 15 rollouts (3 plants × 5)" in res.output, res.output


def test_diverging_rollouts_of_a_qp_policy_are_masked_and_counted(tmp_path):
    # some initial states are ~1.7e308: those rollouts overflow to inf within a step (the QP then sees
    # a non-finite observation) and must be reported as failed, the others evaluate normally
    init = "eval.initial_state={states: {position: {choice: [0.5, 1.7e+308]}, velocity: {choice: [0.1, 1.7e+308]}}}"
    res = invoke("eval", MPC, "--untrained", "--out", tmp_path, "--fleet", "64", "--set", init)
    assert res.exit_code == 0, res.output
    ev = json.loads(next((tmp_path / "di_mpc").glob("eval-untrained-*.json")).read_text(),
                    parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    assert 0 < ev["failed_rollouts"] < 64
    assert np.isfinite(ev["metrics"]["J"]["mean"])
