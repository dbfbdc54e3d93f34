"""rollouts.mcap plays in Foxglove: real, non-overlapping time windows; foxglove.FrameTransforms
and foxglove.SceneUpdate for the vehicle, decoded back with the mcap reader and the Foxglove
protobuf schemas embedded in the file (mcap-protobuf-support)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from e2eqp_cli.evaluate import run_evaluation
from e2eqp_cli.logs.mcap import RolloutLog, read_mcap
from e2eqp_cli.logs.scene import LAYOUT_PLANTS, foxglove_layout

ROOT = Path(__file__).resolve().parents[2]
SPECS = ROOT / "specs"


def _decoded(path):
    out = {}
    with open(path, "rb") as fh:
        r = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, message, msg in r.iter_decoded_messages(topics=["/tf", "/vehicle/scene"]):
            out.setdefault(channel.topic, []).append((schema.name, message.log_time, msg))
    return out


@pytest.mark.parametrize("spec,T", [("cartpole_projection.yaml", 8), ("lander_nominal.yaml", 6), ("quadrotor_learned.yaml", 6)])
def test_vehicle_frames_and_scene_decode_with_foxglove_schemas(tmp_path, spec, T):
    res = run_evaluation(SPECS / spec, tmp_path, untrained=True, fleet=3,
                         overrides=[f"objective.horizon={T}", "eval.horizon=null", "log.rollouts=2"]
                         if spec.startswith("cartpole") else [f"objective.horizon={T}", "log.rollouts=2"])
    path = Path(res.summary["mcap"])
    back = read_mcap(path)
    dec = _decoded(path)
    tf, sc = dec["/tf"], dec["/vehicle/scene"]
    assert {s for s, _, _ in tf} == {"foxglove.FrameTransforms"}
    assert {s for s, _, _ in sc} == {"foxglove.SceneUpdate"}
    n_steps = len(back["topics"]["/rollout/eval/0/state"]["t"])
    assert len(tf) == 2 * n_steps  # one message per step of each of the 2 rollouts
    frames = {t.child_frame_id for _, _, m in tf for t in m.transforms} | {"world"}
    for _, _, m in sc:  # every entity sits in a frame that /tf provides
        assert {e.frame_id for e in m.entities} <= frames
    st = back["topics"]["/rollout/eval/0/state"]
    first = [m for _, _, m in tf[:n_steps]]
    kind, root = {"cartpole_projection.yaml": ("p", "cart"), "lander_nominal.yaml": ("y", "lander"),
                  "quadrotor_learned.yaml": ("px", "body")}[spec]
    xs = [next(t for t in m.transforms if t.child_frame_id == root).translation.x for m in first]
    np.testing.assert_allclose(xs, st[kind])
    # the transform's timestamp is the message's log time
    ts = first[3].transforms[0].timestamp
    assert ts.seconds * 10**9 + ts.nanos == tf[3][1]


def test_lander_frames_are_the_plant_geometry(tmp_path):
    res = run_evaluation(SPECS / "lander_nominal.yaml", tmp_path, untrained=True, fleet=1,
                         overrides=["objective.horizon=5", "log.rollouts=1"])
    back = read_mcap(res.summary["mcap"])
    st, u = back["topics"]["/rollout/eval/0/state"], back["topics"]["/rollout/eval/0/input"]
    tf = [m for _, _, m in _decoded(res.summary["mcap"])["/tf"]]

    def R(q):  # rotation matrix of a decoded quaternion
        x, y, z, w = q.x, q.y, q.z, q.w
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                         [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                         [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])

    for t in range(4):
        fr = {f.child_frame_id: f for f in tf[t].transforms}
        Rb = R(fr["lander"].rotation)
        phi = st["phi"][t]
        np.testing.assert_allclose(Rb @ [0, 0, 1], [np.sin(phi), 0, np.cos(phi)], atol=1e-12)
        # the plume (engine −z) points opposite the thrust direction (sin(φ+δ), cos(φ+δ))
        d = Rb @ R(fr["engine"].rotation) @ [0, 0, -1]
        a = phi + u["gimbal"][t]
        np.testing.assert_allclose(d, [-np.sin(a), 0, -np.cos(a)], atol=1e-12)
        # the fuel pendulum (slosh −z) hangs at the absolute angle ψ
        f = Rb @ R(fr["slosh"].rotation) @ [0, 0, -1]
        psi = st["psi"][t]
        np.testing.assert_allclose(f, [-np.sin(psi), 0, -np.cos(psi)], atol=1e-12)


def test_rollouts_have_their_own_real_time_windows(tmp_path):
    log = RolloutLog(tmp_path / "r.mcap", {"spec": "x: 1"}, start_ns=1_700_000_000 * 10**9)
    for i in range(3):
        log.add(i, 0.1, {"state": (["a"], np.arange(11.0)[:, None] * (i + 1))}, loss=float(i), label="eval")
    log.flush()
    back = read_mcap(tmp_path / "r.mcap")
    starts = [back["topics"][f"/rollout/eval/{i}/state"]["log_time"][0] for i in range(3)]
    ends = [back["topics"][f"/rollout/eval/{i}/state"]["log_time"][-1] for i in range(3)]
    assert starts[0] == 1_700_000_000 * 10**9
    assert all(ends[i] + 10**9 == starts[i + 1] for i in range(2))  # one after another, 1 s apart
    np.testing.assert_allclose(back["topics"]["/rollout/eval/1/state"]["t"], np.arange(11) * 0.1)
    shared = back["topics"]["/vehicle/state"]
    assert len(shared["a"]) == 33 and np.all(np.diff(shared["log_time"]) > 0)
    # a resumed log keeps the windows and appends after them
    log2 = RolloutLog.resume(tmp_path / "r.mcap", {"spec": "x: 1"})
    log2.add(0, 0.1, {"state": (["a"], np.zeros((5, 1)))}, label="more")
    log2.flush()
    back2 = read_mcap(tmp_path / "r.mcap")
    assert back2["topics"]["/rollout/eval/2/state"]["log_time"][0] == starts[2]
    assert back2["topics"]["/rollout/more/0/state"]["log_time"][0] == ends[2] + 10**9


def test_default_start_is_the_wall_clock(tmp_path):
    import time

    log = RolloutLog(tmp_path / "r.mcap")
    log.add(0, 0.5, {"state": (["a"], np.zeros((3, 1)))})
    log.flush()
    t0 = read_mcap(tmp_path / "r.mcap")["topics"]["/rollout/0/state"]["log_time"][0]
    assert abs(t0 / 1e9 - time.time()) < 120  # not 1970-01-01


@pytest.mark.parametrize("kind", sorted(LAYOUT_PLANTS))
def test_shipped_layouts(kind):
    import e2eqp_cli.logs as logs

    shipped = json.loads((Path(logs.__file__).parent / "layouts" / f"{kind}.json").read_text())
    assert shipped == foxglove_layout(kind)
    from e2eqp_cli.plants import make_plant

    plant = make_plant(kind)
    for panel, topic, names in (("Plot!states", "/vehicle/state", plant.state_names),
                                ("Plot!inputs", "/vehicle/input", plant.input_names)):
        for p in shipped["configById"][panel]["paths"]:
            t, field = p["value"].split(".", 1)
            assert t == topic and field in names
    assert shipped["configById"]["3D!vehicle"]["topics"] == {"/vehicle/scene": {"visible": True}}


def test_eval_logs_the_worst_vehicles_worst_first(tmp_path):
    from e2eqp_cli.compare import read_per_vehicle

    res = run_evaluation(ROOT / "tests" / "assets" / "di_projection.yaml", tmp_path, untrained=True, fleet=30,
                         overrides=["log.rollouts=3"])
    v = read_per_vehicle(Path(res.path).with_suffix(".csv"))
    worst = np.argsort(-v["J"])[:3]
    picked = res.summary["mcap_rollouts"]
    assert [p["vehicle"] for p in picked] == worst.tolist() and [p["rank"] for p in picked] == [0, 1, 2]
    back = read_mcap(res.summary["mcap"])
    for p in picked:  # /rollout/eval/<rank> is that vehicle's trajectory
        st = back["topics"][f"/rollout/eval/{p['rank']}/state"]
        assert st["position"][0] == pytest.approx(v["x0.position"][p["vehicle"]])
        assert back["topics"][f"/rollout/eval/{p['rank']}/loss"]["J"][0] == pytest.approx(v["J"][p["vehicle"]])
    msgs = back["topics"]["/vehicle/rollout"]
    assert msgs["vehicle"].tolist() == worst.tolist()


def test_each_rollouts_scene_has_its_own_plant_parameters(tmp_path):
    """The 3D scene of each logged rollout is drawn with that vehicle's drawn slosh length (the
    fuel pendulum's line and mass sit at −l3 of its own plant), read back with the foxglove schemas."""
    from e2eqp_cli.compare import read_per_vehicle

    res = run_evaluation(SPECS / "lander_nominal.yaml", tmp_path, untrained=True, fleet=6,
                         overrides=["eval.horizon=5", "log.rollouts=3"])
    v = read_per_vehicle(Path(res.path).with_suffix(".csv"))
    back = read_mcap(res.summary["mcap"])
    picked = res.summary["mcap_rollouts"]
    windows = []
    for p in picked:
        t = back["topics"][f"/rollout/eval/{p['rank']}/state"]["log_time"]
        windows.append((int(t[0]), int(t[-1]), v["p.slosh_length"][p["vehicle"]]))
    assert len({round(w[2], 9) for w in windows}) == 3, "three different drawn slosh lengths"
    meta = back["topics"]["/vehicle/rollout"]
    for p, params in zip(picked, meta["params"]):  # the rollout message names the parameters too
        assert params["slosh_length"] == pytest.approx(v["p.slosh_length"][p["vehicle"]], rel=1e-12)
    seen = 0
    for _, ns, msg in _decoded(res.summary["mcap"])["/vehicle/scene"]:
        fuel = next(e for e in msg.entities if e.id == "fuel")
        l3 = next(w[2] for w in windows if w[0] <= ns <= w[1])
        assert fuel.spheres[0].pose.position.z == pytest.approx(-l3, rel=1e-12)
        assert fuel.lines[0].points[1].z == pytest.approx(-l3, rel=1e-12)
        seen += 1
    assert seen >= 3
