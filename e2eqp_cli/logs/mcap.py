"""Rollouts to MCAP, written with the Foxglove SDK so that Foxglove opens and plays them.

Topics, per logged rollout i: `/rollout/<label>/<i>/state`, `/input`, `/disturbance`,
`/estimate`, `/qp` (iterations, status), `/loss` (one message at the end), `/pose`
(`foxglove.PoseInFrame`, for plants with a pose). Shared by all rollouts, one after the other:
`/vehicle/state`, `/vehicle/input`, `/vehicle/rollout` (which rollout is playing), and for
the cart-pole, the lander and the quadrotor `/tf` (`foxglove.FrameTransforms`) with a
`/vehicle/scene` (`foxglove.SceneUpdate`) drawing the vehicle in its moving frames, so the 3D
panel animates (see `e2eqp_cli.logs.scene`; layouts for Foxglove are shipped in
`e2eqp_cli/logs/layouts/`).

Time axis: every rollout has its own time window on a real clock. The first starts at the
log's start time (the run's wall-clock start, whole seconds), each next one a second after the
previous ends; within a window the log time is start + the simulated time, and every message
also carries the simulated time ``t`` (s). A resumed log keeps the windows already written.
The resolved spec and package versions are written as metadata.

The file is rewritten whole and replaced atomically each time rollouts are added, so a run that
is killed at any moment leaves the previous complete, valid file behind.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

POSE_SCHEMA = {
    "title": "foxglove.PoseInFrame",
    "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "frame_id": {"type": "string"},
        "pose": {
            "type": "object",
            "properties": {
                "position": {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}},
                "orientation": {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}},
            },
        },
    },
}


def _schema(title: str, names: list[str]) -> dict:
    return {
        "title": title,
        "type": "object",
        "properties": {"t": {"type": "number", "description": "simulated time (s)"},
                       **{n: {"type": "number"} for n in names}},
    }


@dataclass
class _Series:
    names: list[str]
    data: np.ndarray  # (T, k)


@dataclass
class LoggedRollout:
    index: int
    dt: float
    series: dict[str, _Series] = field(default_factory=dict)
    loss: float | None = None
    pose: np.ndarray | None = None  # (T, 7): x, y, z, qx, qy, qz, qw
    label: str = ""
    start_ns: int | None = None  # the rollout's time window starts here (assigned on flush)
    info: dict = field(default_factory=dict)  # extra fields of its /vehicle/rollout message
    params: dict = field(default_factory=dict)  # this rollout's plant parameters (name -> value): the 3D scene's geometry

    @property
    def steps(self) -> int:
        return max((s.data.shape[0] for s in self.series.values()), default=1)

    @property
    def end_ns(self) -> int:
        return int(self.start_ns or 0) + int(round((self.steps - 1) * self.dt * 1e9))


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


class RolloutLog:
    """Collects rollouts and (re)writes a complete MCAP file atomically on `flush()`."""

    #: gap between two rollouts' time windows
    GAP_NS = 10**9

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None, start_ns: int | None = None):
        self.path = Path(path)
        self.metadata = {k: str(v) for k, v in (metadata or {}).items()}
        self.rollouts: list[LoggedRollout] = []
        self.start_ns = int(start_ns) if start_ns is not None else (time.time_ns() // 10**9) * 10**9

    @classmethod
    def resume(cls, path: str | Path, metadata: dict[str, str] | None = None) -> RolloutLog:
        """A log that keeps the rollouts already in `path` (a resumed run appends to them)."""
        log = cls(path, metadata)
        if not Path(path).exists():
            return log
        back = read_mcap(path)
        found: dict[tuple[str, int], LoggedRollout] = {}
        for topic, rec in back["topics"].items():
            if not topic.startswith("/rollout/"):
                continue  # the shared /vehicle/* and /tf topics are rebuilt from the rollouts
            head, idx, group = topic.rsplit("/", 2)
            label = head.removeprefix("/rollout").strip("/")
            key = (label, int(idx))
            t = rec.get("t")
            dt = float(t[1] - t[0]) if t is not None and len(t) > 1 else 0.0
            r = found.setdefault(key, LoggedRollout(index=int(idx), dt=dt, label=label))
            if dt:
                r.dt = dt
            if len(rec.get("log_time", ())):
                t0 = int(rec["log_time"][0]) - int(round(float(rec["t"][0]) * 1e9)) if "t" in rec else int(rec["log_time"][0])
                r.start_ns = t0 if r.start_ns is None else min(r.start_ns, t0)
            if group == "loss":
                r.loss = float(rec["J"][0])
            elif group == "pose":
                r.pose = np.concatenate([rec["position"], rec["orientation"]], axis=1)
            else:
                names = [k for k in rec if k not in ("t", "log_time")]
                r.series[group] = _Series(names, np.stack([rec[k] for k in names], axis=1))
        meta = back["topics"].get("/vehicle/rollout", {})
        for prefix, params in zip(meta.get("topic_prefix", ()), meta.get("params", ())):
            head, idx = prefix.rsplit("/", 1)
            r = found.get((head.removeprefix("/rollout").strip("/"), int(idx)))
            if r is not None and isinstance(params, dict):
                r.params = {k: float(v) for k, v in params.items()}
        log.rollouts = sorted(found.values(), key=lambda r: (r.start_ns or 0))
        if log.rollouts:
            log.start_ns = min(r.start_ns or log.start_ns for r in log.rollouts)
        return log

    def add(self, index: int, dt: float, signals: dict[str, tuple[list[str], np.ndarray]], *,
            loss: float | None = None, pose: np.ndarray | None = None, label: str = "", params: dict | None = None) -> None:
        r = LoggedRollout(index=index, dt=float(dt), loss=loss, pose=pose, label=label,
                          params={k: float(v) for k, v in (params or {}).items()})
        # a resumed run logs again what it logged before the kill: replace, never duplicate channels
        self.rollouts = [o for o in self.rollouts if (o.label, o.index) != (label, index)]
        for group, (names, arr) in signals.items():
            arr = np.asarray(arr, dtype=np.float64)
            if arr.ndim == 1:
                arr = arr[:, None]
            if arr.shape[1] != len(names):
                raise ValueError(f"signal `{group}`: {len(names)} names for {arr.shape[1]} columns")
            r.series[group] = _Series(list(names), arr)
        self.rollouts.append(r)

    def _assign_windows(self) -> None:
        nxt = self.start_ns
        for r in self.rollouts:
            if r.start_ns is not None:
                nxt = max(nxt, r.end_ns + self.GAP_NS)
        for r in self.rollouts:
            if r.start_ns is None:
                r.start_ns = nxt
                nxt = r.end_ns + self.GAP_NS

    def flush(self) -> Path:
        import foxglove

        from e2eqp_cli.logs import scene as scene_mod

        self._assign_windows()
        tmp = self.path.with_suffix(self.path.suffix + ".tmp")
        ctx = foxglove.Context()
        writer = foxglove.open_mcap(tmp, allow_overwrite=True, context=ctx)
        channels: dict[str, object] = {}

        def json_channel(topic: str, title: str, schema: dict):
            if topic not in channels:
                channels[topic] = foxglove.Channel(
                    topic, schema=foxglove.Schema(name=title, encoding="jsonschema", data=json.dumps(schema).encode()),
                    message_encoding="json", context=ctx)
            return channels[topic]

        def log_json(topic, title, schema, msg, ns):
            json_channel(topic, title, schema).log(json.dumps(msg).encode(), log_time=ns)

        vehicle = scene_mod.vehicle_for(self.metadata)
        try:
            for r in self.rollouts:
                prefix = f"/rollout/{r.label + '/' if r.label else ''}{r.index}"
                t_ns = lambda t, r=r: int(r.start_ns) + int(round(t * r.dt * 1e9))  # noqa: E731
                for group, ser in r.series.items():
                    sch = _schema(f"e2eqp.{group}", ser.names)
                    shared = f"/vehicle/{group}" if group in ("state", "input") else None
                    for t in range(ser.data.shape[0]):
                        msg = {"t": t * r.dt, **{n: _finite(v) for n, v in zip(ser.names, ser.data[t])}}
                        log_json(f"{prefix}/{group}", f"e2eqp.{group}", sch, msg, t_ns(t))
                        if shared:
                            log_json(shared, f"e2eqp.{group}", sch, msg, t_ns(t))
                log_json("/vehicle/rollout", "e2eqp.rollout", ROLLOUT_SCHEMA,
                         {"t": 0.0, "label": r.label, "index": r.index, "topic_prefix": prefix,
                          "J": None if r.loss is None else _finite(r.loss),
                          "duration_s": (r.steps - 1) * r.dt, "params": r.params, **r.info}, t_ns(0))
                if r.loss is not None:
                    T = r.steps
                    log_json(f"{prefix}/loss", "e2eqp.loss", _schema("e2eqp.loss", ["J"]),
                             {"t": (T - 1) * r.dt, "J": _finite(r.loss)}, t_ns(T - 1))
                if r.pose is not None:
                    for t, row in enumerate(np.asarray(r.pose, dtype=np.float64)):
                        ns = t_ns(t)
                        msg = {
                            "timestamp": {"sec": ns // 10**9, "nsec": ns % 10**9},
                            "frame_id": "world",
                            "pose": {"position": dict(zip("xyz", map(float, row[:3]))),
                                     "orientation": dict(zip("xyzw", map(float, row[3:7])))},
                        }
                        log_json(f"{prefix}/pose", "foxglove.PoseInFrame", POSE_SCHEMA, msg, ns)
                if vehicle is not None and "state" in r.series:
                    ser = r.series["state"]
                    u = r.series.get("input")
                    vehicle.for_rollout(r.params).log(ctx, channels, ser.names, ser.data, None if u is None else u.data,
                                [t_ns(t) for t in range(ser.data.shape[0])])
            if self.metadata:
                writer.write_metadata("e2eqp", self.metadata)
        finally:
            writer.close()
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, self.path)
        return self.path


ROLLOUT_SCHEMA = {
    "title": "e2eqp.rollout",
    "type": "object",
    "properties": {
        "t": {"type": "number"}, "label": {"type": "string"}, "index": {"type": "integer"},
        "topic_prefix": {"type": "string"}, "J": {"type": ["number", "null"]}, "duration_s": {"type": "number"},
        "vehicle": {"type": "integer", "description": "index of the vehicle in the evaluation fleet (eval.csv)"},
        "rank": {"type": "integer", "description": "0 = the fleet's worst J"},
        "params": {"type": "object", "description": "the rollout's plant parameters (randomized ones at their drawn value)",
                   "additionalProperties": {"type": "number"}},
    },
}


def log_worst_rollouts(exp, traj, J, path: Path, metadata: dict, label: str, k: int) -> list[dict]:
    """Log the k rollouts of the fleet with the largest J (non-finite first) as `<label>/0` (the
    worst), `<label>/1`, …; each one's /vehicle/rollout message names its fleet vehicle index.
    Returns [{"rank", "vehicle", "J"}]."""
    import torch

    from e2eqp_cli.evaluate import take_rollouts, worst_order

    Jn = J.detach().double().cpu().numpy().reshape(-1)
    order = worst_order(Jn, k)
    t2 = take_rollouts(traj, torch.as_tensor(order, dtype=torch.long))
    return log_selected_rollouts(exp, t2, Jn[order], order, path, metadata, label)


def log_selected_rollouts(exp, traj, J, vehicles, path: Path, metadata: dict, label: str) -> list[dict]:
    """Log every rollout of `traj` (already the chosen ones, worst first) as `<label>/<rank>`;
    `vehicles` are their indices in the fleet, named in each /vehicle/rollout message."""
    from e2eqp_cli.logs.rollouts import log_rollouts

    Jn = np.asarray(J, dtype=np.float64).reshape(-1)
    log = log_rollouts(exp, traj, Jn, Path(path), metadata, label, len(Jn))
    picked = [{"rank": r, "vehicle": int(v), "J": _finite(float(j))} for r, (v, j) in enumerate(zip(vehicles, Jn))]
    for r, p in zip(log.rollouts, picked):
        r.info = {"vehicle": p["vehicle"], "rank": p["rank"]}
    log.flush()
    return picked


def read_mcap(path: str | Path) -> dict:
    """Read an e2eqp MCAP back: {"metadata": {...}, "schemas": {topic: schema name},
    "topics": {topic: {"t": (T,), field: (T,) ...}}} (pose topics give position/orientation arrays)."""
    from mcap.reader import make_reader

    topics: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    schemas: dict[str, str] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for schema, channel, message in reader.iter_messages():
            schemas[channel.topic] = schema.name if schema else ""
            if channel.message_encoding != "json":  # foxglove protobuf messages (/tf, /vehicle/scene)
                topics[channel.topic]["log_time"].append(message.log_time)
                continue
            msg = json.loads(message.data)
            if not isinstance(msg, dict):
                continue
            rec = topics[channel.topic]
            rec["log_time"].append(message.log_time)
            if "pose" in msg:
                p = msg["pose"]
                rec["position"].append([p["position"][k] for k in "xyz"])
                rec["orientation"].append([p["orientation"][k] for k in "xyzw"])
            else:
                for k, v in msg.items():
                    if isinstance(v, str):
                        continue
                    rec[k].append(np.nan if v is None else v)
    out = {t: {k: np.asarray(v) for k, v in rec.items()} for t, rec in topics.items()}
    return {"metadata": meta, "schemas": schemas, "topics": out}
