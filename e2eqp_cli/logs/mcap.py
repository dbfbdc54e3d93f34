"""Rollouts to MCAP, with JSON-schema channels that Foxglove opens, and a reader back to arrays.

Topics, per logged rollout i: `/rollout/<i>/state`, `/input`, `/disturbance`, `/estimate`,
`/qp` (iterations, status), `/loss` (one message at the end), `/pose` (`foxglove.PoseInFrame`,
for plants with a planar or spatial pose). Log times are the simulated time in nanoseconds.
The resolved spec and package versions are written as metadata.

The file is rewritten whole and replaced atomically each time rollouts are added, so a run that
is killed at any moment leaves the previous complete, valid file behind.
"""

from __future__ import annotations

import json
import math
import os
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


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


class RolloutLog:
    """Collects rollouts and (re)writes a complete MCAP file atomically on `flush()`."""

    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None):
        self.path = Path(path)
        self.metadata = {k: str(v) for k, v in (metadata or {}).items()}
        self.rollouts: list[LoggedRollout] = []

    @classmethod
    def resume(cls, path: str | Path, metadata: dict[str, str] | None = None) -> RolloutLog:
        """A log that keeps the rollouts already in `path` (a resumed run appends to them)."""
        log = cls(path, metadata)
        if not Path(path).exists():
            return log
        back = read_mcap(path)
        found: dict[tuple[str, int], LoggedRollout] = {}
        for topic, rec in back["topics"].items():
            head, idx, group = topic.rsplit("/", 2)
            label = head.removeprefix("/rollout").strip("/")
            key = (label, int(idx))
            t = rec.get("t")
            dt = float(t[1] - t[0]) if t is not None and len(t) > 1 else 0.0
            r = found.setdefault(key, LoggedRollout(index=int(idx), dt=dt, label=label))
            if dt:
                r.dt = dt
            if group == "loss":
                r.loss = float(rec["J"][0])
            elif group == "pose":
                r.pose = np.concatenate([rec["position"], rec["orientation"]], axis=1)
            else:
                names = [k for k in rec if k not in ("t", "log_time")]
                r.series[group] = _Series(names, np.stack([rec[k] for k in names], axis=1))
        log.rollouts = list(found.values())
        return log

    def add(self, index: int, dt: float, signals: dict[str, tuple[list[str], np.ndarray]], *,
            loss: float | None = None, pose: np.ndarray | None = None, label: str = "") -> None:
        r = LoggedRollout(index=index, dt=float(dt), loss=loss, pose=pose, label=label)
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

    def flush(self) -> Path:
        from mcap.writer import Writer

        tmp = self.path.with_suffix(self.path.suffix + ".tmp")
        with open(tmp, "wb") as fh:
            w = Writer(fh)
            w.start(profile="", library="e2eqp")
            if self.metadata:
                w.add_metadata("e2eqp", self.metadata)
            schemas: dict[tuple, int] = {}
            for r in self.rollouts:
                prefix = f"/rollout/{r.label + '/' if r.label else ''}{r.index}"
                for group, s in r.series.items():
                    key = (group, tuple(s.names))
                    if key not in schemas:
                        schemas[key] = w.register_schema(
                            name=f"e2eqp.{group}", encoding="jsonschema",
                            data=json.dumps(_schema(f"e2eqp.{group}", s.names)).encode(),
                        )
                    ch = w.register_channel(topic=f"{prefix}/{group}", message_encoding="json", schema_id=schemas[key])
                    for t in range(s.data.shape[0]):
                        ns = int(round(t * r.dt * 1e9))
                        msg = {"t": t * r.dt, **{n: _finite(v) for n, v in zip(s.names, s.data[t])}}
                        w.add_message(ch, log_time=ns, data=json.dumps(msg).encode(), publish_time=ns)
                if r.loss is not None:
                    if ("loss",) not in schemas:
                        schemas[("loss",)] = w.register_schema(
                            name="e2eqp.loss", encoding="jsonschema", data=json.dumps(_schema("e2eqp.loss", ["J"])).encode()
                        )
                    ch = w.register_channel(topic=f"{prefix}/loss", message_encoding="json", schema_id=schemas[("loss",)])
                    T = max((s.data.shape[0] for s in r.series.values()), default=1)
                    ns = int(round((T - 1) * r.dt * 1e9))
                    w.add_message(ch, log_time=ns, data=json.dumps({"t": (T - 1) * r.dt, "J": _finite(r.loss)}).encode(), publish_time=ns)
                if r.pose is not None:
                    if ("pose",) not in schemas:
                        schemas[("pose",)] = w.register_schema(
                            name="foxglove.PoseInFrame", encoding="jsonschema", data=json.dumps(POSE_SCHEMA).encode()
                        )
                    ch = w.register_channel(topic=f"{prefix}/pose", message_encoding="json", schema_id=schemas[("pose",)])
                    for t, row in enumerate(np.asarray(r.pose, dtype=np.float64)):
                        ns = int(round(t * r.dt * 1e9))
                        msg = {
                            "timestamp": {"sec": ns // 10**9, "nsec": ns % 10**9},
                            "frame_id": "world",
                            "pose": {"position": dict(zip("xyz", map(float, row[:3]))),
                                     "orientation": dict(zip("xyzw", map(float, row[3:7])))},
                        }
                        w.add_message(ch, log_time=ns, data=json.dumps(msg).encode(), publish_time=ns)
            w.finish()
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.path)
        return self.path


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
            msg = json.loads(message.data)
            rec = topics[channel.topic]
            rec["log_time"].append(message.log_time)
            if "pose" in msg:
                p = msg["pose"]
                rec["position"].append([p["position"][k] for k in "xyz"])
                rec["orientation"].append([p["orientation"][k] for k in "xyzw"])
            else:
                for k, v in msg.items():
                    rec[k].append(np.nan if v is None else v)
    out = {t: {k: np.asarray(v) for k, v in rec.items()} for t, rec in topics.items()}
    return {"metadata": meta, "schemas": schemas, "topics": out}
