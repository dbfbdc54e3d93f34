"""The vehicle in Foxglove's 3D panel: `foxglove.FrameTransforms` on `/tf` for every step and a
`foxglove.SceneUpdate` on `/vehicle/scene` whose entities sit in the moving frames.

World frame `world`: x right / east, y into the screen / north, z up. The planar plants move in
the world x–z plane. Frames and entities per plant:

- cart-pole: `cart` at (p, 0, 0); `pole` turned about −y by θ, so its −z axis (the pole, length
  l) points from the pivot to the point mass at (p + l sin θ, −l cos θ); cart box, rail, pole, mass.
- lander: `lander` at (y, 0, z) turned by φ about y (body axis (sin φ, 0, cos φ)); `engine` at
  −l₁ on the body axis turned by the gimbal δ (the plume points down its −z); `slosh` at the hinge
  −l₂ turned to the absolute slosh angle ψ, the fuel mass at −l₃ on its −z; ground and target pad.
- quadrotor: `body` at (p_x, p_y, p_z) with roll/pitch (Z-Y-X, yaw 0), frame arms, thrust arrow.

The plant kind and its nominal parameters come from the resolved spec in the log's metadata; each
rollout's own parameters (a randomized pole or slosh length, thrust arm, …, as drawn for that
rollout) override them in its scene (`Vehicle.for_rollout`).
"""

from __future__ import annotations

import numpy as np


def _quat_y(a: np.ndarray) -> np.ndarray:
    """(T, 4) quaternions (x, y, z, w) of rotations by a about +y: (0, 0, 1) -> (sin a, 0, cos a)."""
    a = np.asarray(a, dtype=float)
    z = np.zeros_like(a)
    return np.stack([z, np.sin(a / 2), z, np.cos(a / 2)], axis=1)


def _quat_roll_pitch(roll: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    """R = R_y(pitch) R_x(roll) as (T, 4) quaternions."""
    cy, sy = np.cos(pitch / 2), np.sin(pitch / 2)
    cx, sx = np.cos(roll / 2), np.sin(roll / 2)
    return np.stack([cy * sx, cx * sy, -sy * sx, cy * cx], axis=1)


class Vehicle:
    """Frames (name, parent, translation (T, 3), rotation (T, 4)) and static entities in them."""

    #: seconds between two re-sends of the scene within a rollout (so seeking finds it)
    RESEND_S = 1.0

    def __init__(self, kind: str, params: dict, reference=None):
        self.kind, self.params, self.reference = kind, params, reference

    def for_rollout(self, params: dict | None) -> Vehicle:
        """This vehicle with one rollout's own plant parameters over the spec's nominal ones."""
        if not params:
            return self
        return Vehicle(self.kind, {**self.params, **params}, self.reference)

    # ------------------------------------------------------------------ geometry
    def frames(self, names, X, U):
        ix = {n: i for i, n in enumerate(names)}
        col = lambda n: X[:, ix[n]]  # noqa: E731
        T = X.shape[0]
        zero = np.zeros(T)
        ident = np.tile([0.0, 0.0, 0.0, 1.0], (T, 1))
        if self.kind == "cartpole":
            return [("cart", "world", np.stack([col("p"), zero, zero], 1), ident),
                    ("pole", "cart", np.zeros((T, 3)), _quat_y(-col("theta")))]
        if self.kind == "lander":
            l1 = float(self.params.get("thrust_arm", 1.5))
            l2 = float(self.params.get("slosh_hinge", 0.3))
            delta = U[:, 1] if U is not None and U.shape[1] > 1 else zero
            delta = np.concatenate([delta, delta[-1:]])[:T] if len(delta) < T else delta[:T]
            return [("lander", "world", np.stack([col("y"), zero, col("z")], 1), _quat_y(col("phi"))),
                    ("engine", "lander", np.tile([0.0, 0.0, -l1], (T, 1)), _quat_y(delta)),
                    ("slosh", "lander", np.tile([0.0, 0.0, -l2], (T, 1)), _quat_y(col("psi") - col("phi")))]
        if self.kind == "quadrotor":
            return [("body", "world", np.stack([col("px"), col("py"), col("pz")], 1),
                     _quat_roll_pitch(col("roll"), col("pitch")))]
        raise ValueError(f"no 3D geometry for plant `{self.kind}`")

    def entities(self, m):
        """(frame_id, id, dict of primitive lists) of the vehicle's static entities."""
        V, Q, C = m.Vector3, m.Quaternion, m.Color
        I = Q(x=0.0, y=0.0, z=0.0, w=1.0)  # noqa: E741

        def cube(x, y, z, sx, sy, sz, color):
            return m.CubePrimitive(pose=m.Pose(position=V(x=x, y=y, z=z), orientation=I), size=V(x=sx, y=sy, z=sz), color=color)

        def sphere(x, y, z, d, color):
            return m.SpherePrimitive(pose=m.Pose(position=V(x=x, y=y, z=z), orientation=I), size=V(x=d, y=d, z=d), color=color)

        def line(pts, color, width):
            return m.LinePrimitive(type=m.LinePrimitiveLineType.LineStrip, pose=m.Pose(position=V(x=0.0, y=0.0, z=0.0), orientation=I),
                                   thickness=width, scale_invariant=False,
                                   points=[m.Point3(x=float(a), y=float(b), z=float(c)) for a, b, c in pts], color=color)

        grey, blue, red, orange, green = (C(r=0.5, g=0.5, b=0.5, a=1.0), C(r=0.2, g=0.4, b=0.9, a=1.0),
                                          C(r=0.9, g=0.2, b=0.2, a=1.0), C(r=1.0, g=0.6, b=0.1, a=0.9),
                                          C(r=0.2, g=0.7, b=0.3, a=1.0))
        if self.kind == "cartpole":
            l = float(self.params.get("pole_length", 0.5))  # noqa: E741
            return [("world", "rail", {"lines": [line([(-10, 0, -0.08), (10, 0, -0.08)], grey, 0.02)]}),
                    ("cart", "cart", {"cubes": [cube(0, 0, 0, 0.3, 0.2, 0.15, blue)]}),
                    ("pole", "pole", {"lines": [line([(0, 0, 0), (0, 0, -l)], grey, 0.03)],
                                      "spheres": [sphere(0, 0, -l, 0.1, red)]})]
        if self.kind == "lander":
            l1 = float(self.params.get("thrust_arm", 1.5))
            l3 = float(self.params.get("slosh_length", 0.5))
            ref = 0.0 if self.reference is None else float(self.reference[0])
            return [("world", "ground", {"cubes": [cube(0, 0, -0.05, 200, 20, 0.1, C(r=0.6, g=0.6, b=0.55, a=1.0))],
                                         "spheres": [sphere(ref, 0, 0.0, 2.0, green)]}),
                    ("lander", "body", {"cubes": [cube(0, 0, 1.5 - l1 + 1.5, 2.4, 2.4, 6.0, C(r=0.85, g=0.85, b=0.9, a=1.0))]}),
                    ("engine", "plume", {"lines": [line([(0, 0, 0), (0, 0, -4.0)], orange, 0.5)]}),
                    ("slosh", "fuel", {"lines": [line([(0, 0, 0), (0, 0, -l3)], grey, 0.05)],
                                       "spheres": [sphere(0, 0, -l3, 0.6, blue)]})]
        if self.kind == "quadrotor":
            a = 0.046
            ref = [0.0, 0.0, 0.0] if self.reference is None else [float(v) for v in self.reference[:3]]
            return [("world", "target", {"spheres": [sphere(*ref, 0.05, green)]}),
                    ("body", "frame", {"cubes": [cube(0, 0, 0, 0.03, 0.03, 0.015, blue)],
                                       "lines": [line([(-a, -a, 0), (a, a, 0)], grey, 0.006),
                                                 line([(-a, a, 0), (a, -a, 0)], grey, 0.006),
                                                 line([(0, 0, 0), (0, 0, 0.08)], orange, 0.004)]})]
        return []

    # ------------------------------------------------------------------ writing
    def log(self, ctx, channels: dict, names, X, U, times_ns: list[int]) -> None:
        from foxglove import channels as fc
        from foxglove import messages as m

        if "/tf" not in channels:
            channels["/tf"] = fc.FrameTransformsChannel("/tf", context=ctx)
            channels["/vehicle/scene"] = fc.SceneUpdateChannel("/vehicle/scene", context=ctx)
        frames = self.frames(names, X, U)
        ents = self.entities(m)
        every = max(1, int(round(self.RESEND_S / max(1e-9, (times_ns[1] - times_ns[0]) / 1e9)))) if len(times_ns) > 1 else 1
        for t, ns in enumerate(times_ns):
            ts = m.Timestamp(sec=ns // 10**9, nsec=ns % 10**9)
            tf = [m.FrameTransform(timestamp=ts, parent_frame_id=parent, child_frame_id=child,
                                   translation=m.Vector3(x=float(tr[t, 0]), y=float(tr[t, 1]), z=float(tr[t, 2])),
                                   rotation=m.Quaternion(x=float(q[t, 0]), y=float(q[t, 1]), z=float(q[t, 2]), w=float(q[t, 3])))
                  for child, parent, tr, q in frames]
            channels["/tf"].log(m.FrameTransforms(transforms=tf), log_time=ns)
            if t % every == 0:
                se = [m.SceneEntity(timestamp=ts, frame_id=fid, id=eid, frame_locked=True, **prims) for fid, eid, prims in ents]
                channels["/vehicle/scene"].log(m.SceneUpdate(entities=se), log_time=ns)


def vehicle_for(metadata: dict) -> Vehicle | None:
    """The Vehicle of the plant in a log's resolved-spec metadata (None: no spec, no geometry)."""
    text = metadata.get("spec") if metadata else None
    if not text:
        return None
    import yaml

    try:
        spec = yaml.safe_load(text)
    except yaml.YAMLError:
        return None
    if not isinstance(spec, dict) or not isinstance(spec.get("plant"), dict):
        return None
    kind = spec["plant"].get("kind")
    if kind not in ("cartpole", "lander", "quadrotor"):
        return None
    loss = (spec.get("objective") or {}).get("loss") or {}
    ref = loss.get("reference") if isinstance(loss, dict) else None
    if isinstance(ref, list) and not all(isinstance(v, (int, float)) for v in ref):
        ref = None
    return Vehicle(kind, dict(spec["plant"].get("params") or {}), ref)


__all__ = ["Vehicle", "vehicle_for"]


# --------------------------------------------------------------------------- Foxglove layouts
LAYOUT_PLANTS = {
    "cartpole": (("p", "theta"), ("force",), "cart"),
    "lander": (("y", "z", "phi", "psi"), ("thrust", "gimbal"), "lander"),
    "quadrotor": (("px", "py", "pz", "roll", "pitch"), ("roll_cmd", "pitch_cmd", "thrust_cmd"), "body"),
}


def foxglove_layout(kind: str) -> dict:
    """A Foxglove layout: the 3D panel following the vehicle, plots of its states and inputs on
    the log's time axis (`/vehicle/state`, `/vehicle/input`: every rollout in its own window),
    and the `/vehicle/rollout` message naming the rollout that plays."""
    states, inputs, follow = LAYOUT_PLANTS[kind]

    def plot(topic, names):
        return {"paths": [{"value": f"{topic}.{n}", "enabled": True, "timestampMethod": "receiveTime", "label": n}
                          for n in names],
                "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True, "legendDisplay": "floating",
                "isSynced": True, "xAxisVal": "timestamp", "sidebarDimension": 240}

    return {
        "configById": {
            "3D!vehicle": {
                "followTf": follow, "followMode": "follow-position",
                "scene": {"enableStats": False},
                "cameraState": {"distance": {"cartpole": 4.0, "lander": 40.0, "quadrotor": 1.5}[kind], "perspective": True,
                                "phi": 70.0, "thetaOffset": 0.0, "targetOffset": [0, 0, 0]},
                "topics": {"/vehicle/scene": {"visible": True}},
                "transforms": {"showLabel": False, "axisScale": 1.0},
                "layers": {"grid": {"layerId": "foxglove.Grid", "visible": True, "frameLocked": True, "size": 10,
                                    "divisions": 10, "position": [0, 0, 0], "rotation": [0, 0, 0], "order": 1}},
                "publish": {"type": "point"}, "imageMode": {},
            },
            "Plot!states": plot("/vehicle/state", states),
            "Plot!inputs": plot("/vehicle/input", inputs),
            "RawMessages!rollout": {"topicPath": "/vehicle/rollout", "diffEnabled": False, "expansion": "all"},
        },
        "globalVariables": {},
        "userNodes": {},
        "playbackConfig": {"speed": 1.0},
        "layout": {
            "direction": "row", "splitPercentage": 55, "first": "3D!vehicle",
            "second": {"direction": "column", "splitPercentage": 45, "first": "Plot!states",
                       "second": {"direction": "column", "splitPercentage": 70, "first": "Plot!inputs",
                                  "second": "RawMessages!rollout"}},
        },
    }
