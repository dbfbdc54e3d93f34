"""`e2eqp train --resume RUN`: needs nothing but the run, may extend training, refuses any other
change (listing the fields), repairs a metrics line cut by a kill, never duplicates MCAP channels,
one writer per run directory."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import torch
from cli_helpers import ROOT, SPEC, invoke

from e2eqp_cli.runs import load_checkpoint


def _params(run):
    return load_checkpoint(run / "checkpoint.pt")["params"]


def _channels(path):
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return [c.topic for c in make_reader(fh).get_summary().channels.values()]


def test_resume_from_the_run_alone_extends_to_the_uninterrupted_result(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    res = invoke("train", SPEC, "--out", a, "-q", "--set", "train.iterations=4", "--set", "train.checkpoint_every=100")
    assert res.exit_code == 0, res.output
    res = invoke("train", SPEC, "--out", b, "-q", "--set", "train.iterations=2", "--set", "train.checkpoint_every=100")
    assert res.exit_code == 0, res.output
    ra, rb = next((a / "di_projection").iterdir()), next((b / "di_projection").iterdir())
    # no spec, no repeated --set: the run's own spec; a larger train.iterations extends it
    res = invoke("train", "--resume", rb, "-q", "--set", "train.iterations=4")
    assert res.exit_code == 0, res.output
    pa, pb = _params(ra), _params(rb)
    assert load_checkpoint(rb / "checkpoint.pt")["iteration"] == 4
    for k in pa:
        assert torch.equal(pa[k], pb[k]), k
    rows = [json.loads(l) for l in (rb / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows if "iteration" in r] == [0, 1, 2, 3]
    assert "iterations: 4" in (rb / "resolved.yaml").read_text()
    # and again with nothing at all: the (extended) run resumes as it is
    res = invoke("train", "--resume", rb, "-q")
    assert res.exit_code == 0, res.output


def test_resume_refuses_any_other_change_listing_the_fields(run_copy):
    res = invoke("train", "--resume", run_copy, "-q", "--set", "train.lr=0.5", "--seed", "9", "--set", "train.iterations=2")
    assert res.exit_code == 2
    out = res.output
    assert "train.lr: 0.02 in the run, 0.5 now" in out and "seed: 1 in the run, 9 now" in out
    assert "train.iterations: 4 in the run, 2 now" in out and "Traceback" not in out


def test_resume_repairs_a_metrics_line_cut_by_a_kill(run_copy):
    with open(run_copy / "metrics.jsonl", "a") as fh:
        fh.write('{"iteration": 4, "loss": 1.2')  # a kill in the middle of a line
    res = invoke("train", "--resume", run_copy, "-q", "--set", "train.iterations=6")
    assert res.exit_code == 0, res.output
    rows = [json.loads(l) for l in (run_copy / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows if "iteration" in r] == list(range(6))


def test_resume_does_not_duplicate_mcap_channels(run_copy):
    before = _channels(run_copy / "rollouts.mcap")
    assert len(before) == len(set(before))
    # roll the checkpoint back to iteration 0 (as after a kill before the next checkpoint): the
    # resumed run logs iterations it had logged already
    ck = load_checkpoint(run_copy / "checkpoint.pt")
    ck["iteration"] = 0
    torch.save(ck, run_copy / "checkpoint.pt")
    res = invoke("train", "--resume", run_copy, "-q")
    assert res.exit_code == 0, res.output
    after = _channels(run_copy / "rollouts.mcap")
    assert len(after) == len(set(after)) and sorted(after) == sorted(before)


def test_one_writer_per_run_directory(run_copy):
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from e2eqp_cli.runs import RunDir; RunDir(sys.argv[1]).lock(); "
         "print('locked', flush=True); time.sleep(60)", str(run_copy)],
        stdout=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert holder.stdout.readline().strip() == "locked"
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "e2eqp_cli", "train", "--resume", str(run_copy), "-q",
                            "--set", "train.iterations=6"], capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert r.returncode == 1, r.stderr
        assert f"pid {holder.pid}" in r.stderr and "one writer per run" in r.stderr
        assert "Traceback" not in r.stderr and time.perf_counter() - t0 < 60
    finally:
        holder.kill()
        holder.wait()
    rows = [json.loads(l) for l in (run_copy / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows if "iteration" in r] == [0, 1, 2, 3]  # nothing was written
