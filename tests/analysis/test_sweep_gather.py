"""Ray sweep points write into node-local scratch and the driver gathers each run directory into
its own --out: the archive round trip (fast) and a real two-node Ray cluster (slow)."""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import pytest

from e2eqp_cli.errors import SpecError
from e2eqp_cli.sweep import _point_gathered, gather

ROOT = Path(__file__).resolve().parents[2]
SPEC = str(ROOT / "tests" / "assets" / "di_projection.yaml")


def test_a_point_trained_in_scratch_comes_back_whole(tmp_path):
    res = _point_gathered((SPEC, ["train.iterations=2"], "/nonexistent", "p"))
    assert "archive" in res and not Path(res["run"]).is_absolute()
    back = gather(res, tmp_path / "out")
    run = Path(back["run"])
    assert run.parent.parent == tmp_path / "out"
    for f in ("resolved.yaml", "metrics.jsonl", "checkpoint.pt", "rollouts.mcap", "metrics.csv"):
        assert (run / f).exists(), f
    again = gather(res, tmp_path / "out")  # the same run twice: a second name, nothing overwritten
    assert Path(again["run"]) != run and Path(again["run"], "checkpoint.pt").exists()


def test_a_point_from_the_shipped_spec_text_reads_no_spec_file(tmp_path):
    """The driver ships the self-contained text (extends resolved): the worker trains the point
    though neither the spec nor its parent exists at the path it names."""
    import shutil

    from e2eqp_cli.spec_compose import self_contained_text

    src = tmp_path / "specs"
    src.mkdir()
    for f in ("di_mpc.yaml", "di_mpc_tight.yaml"):
        shutil.copy(ROOT / "tests" / "assets" / f, src / f)
    child = src / "di_mpc_tight.yaml"
    text = self_contained_text(child.read_text(), child)
    shutil.rmtree(src)
    res = _point_gathered((str(child), ["train.iterations=2", "sweep=null"], "/nonexistent", "p", text))
    back = gather(res, tmp_path / "out")
    run = Path(back["run"])
    assert run.parent.name == "di_mpc_tight" and (run / "checkpoint.pt").exists()
    assert "input_bounds" in (run / "resolved.yaml").read_text()  # the child's key, merged over the parent
    with pytest.raises(SpecError, match="no such file"):  # without the text the worker would need the file
        _point_gathered((str(child), ["train.iterations=2"], "/nonexistent", "p"))


def test_gather_refuses_archives_that_escape(tmp_path):
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        data = b"x"
        info = tarfile.TarInfo("../evil.txt")
        info.size = len(data)
        tar.addfile(info, io.BytesIO(data))
    with pytest.raises(SpecError, match="unexpected member `../evil.txt`"):
        gather({"run": "a/b", "archive": buf.getvalue()}, tmp_path)


@pytest.mark.slow
def test_sweep_on_a_two_node_ray_cluster(tmp_path):
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    from e2eqp_cli.config import load_spec
    from e2eqp_cli.sweep import run_sweep

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    try:
        ls = load_spec(SPEC, ["train.iterations=30", "sweep={path: seed, values: [3, 4]}"])
        run_sweep(ls, tmp_path / "out", address=cluster.address)
        summary = json.loads((tmp_path / "out" / "di_projection" / "sweep.json").read_text())
        assert len({s["node"] for s in summary}) == 2, "the two points ran on the two nodes"
        for s in summary:
            assert Path(s["run"]).parent.parent == tmp_path / "out"
            assert Path(s["run"], "checkpoint.pt").exists()
    finally:
        ray.shutdown()
        cluster.shutdown()
