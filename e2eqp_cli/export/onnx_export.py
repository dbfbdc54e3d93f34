"""`--to onnx` for the projection and mlp structures: the explicit network.

The projection QP  z* = argmin_{z≥0} ½‖z − (W1 φ + b1)‖²  has the closed-form solution
z* = relu(W1 φ + b1) (its KKT point), so the policy is the one-hidden-layer network

    obs (M, n_obs) → φ = [x_i | sin x_i | cos x_i] → relu(φ W1ᵀ + b1) → s(· W2ᵀ + b2) → clip(lo, hi)

written here with standard ONNX operators (Gather, Sin, Cos, MatMul, Add, Relu, Mul, Max, Min),
in float64 (or float32), with a dynamic batch dimension. Needs the `onnx` package (the `export`
extra); onnxruntime checks it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from e2eqp_cli.errors import SpecError


def build_model(export: dict, float32: bool = False):
    try:
        import onnx
        from onnx import TensorProto, helper, numpy_helper
    except ImportError:
        raise SpecError("export --to onnx needs the `onnx` package: pip install 'e2eqp-cli[export]'") from None
    meta, a = export["meta"], export["arrays"]
    if meta["structure"] not in ("projection", "mlp"):
        raise SpecError(
            f"export --to onnx: only the projection and mlp structures are explicit networks; "
            f"`{meta['structure']}` solves a QP whose active set changes with the observation, which no fixed network computes (use --to c or json)"
        )
    dt = np.float32 if float32 else np.float64
    et = TensorProto.FLOAT if float32 else TensorProto.DOUBLE
    kind = np.array(meta["features"]["kind"])
    idx = np.array(meta["features"]["index"], dtype=np.int64)
    n_obs, nu = meta["sizes"]["n_obs"], meta["sizes"]["nu"]
    init = []

    def const(name, v, dtype=dt):
        init.append(numpy_helper.from_array(np.asarray(v, dtype=dtype), name))
        return name

    nodes = [helper.make_node("Gather", ["obs", const("feat_idx", idx, np.int64)], ["xg"], axis=1)]
    # φ = m_id ∘ x + m_sin ∘ sin x + m_cos ∘ cos x (masks are 0/1: every entry is exactly one term)
    terms = []
    for k, op in (("id", None), ("sin", "Sin"), ("cos", "Cos")):
        mask = (kind == k).astype(dt)
        if not mask.any():
            continue
        src = "xg"
        if op:
            nodes.append(helper.make_node(op, ["xg"], [f"x_{k}"]))
            src = f"x_{k}"
        if mask.all():
            terms.append(src)
            continue
        nodes.append(helper.make_node("Mul", [src, const(f"mask_{k}", mask)], [f"t_{k}"]))
        terms.append(f"t_{k}")
    phi = terms[0]
    for i, t in enumerate(terms[1:]):
        nodes.append(helper.make_node("Add", [phi, t], [f"phi_{i}"]))
        phi = f"phi_{i}"
    # pre-activation v = φ (−Fq)ᵀ + (−q0) = W1 φ + b1; z = relu(v); u = clip(z Cᵀ + d)
    nodes += [helper.make_node("MatMul", [phi, const("W1T", (-a["Fq"]).T)], ["v0"]),
              helper.make_node("Add", ["v0", const("b1", -a["q0"])], ["v"]),
              helper.make_node("Relu", ["v"], ["z"]),
              helper.make_node("MatMul", ["z", const("CT", a["C"].T)], ["u0"]),
              helper.make_node("Add", ["u0", const("d", a["d"])], ["u1"])]
    out = "u1"
    lo, hi = a["lo"], a["hi"]
    if np.isfinite(hi).any():
        big = np.where(np.isfinite(hi), hi, np.finfo(dt).max)
        nodes.append(helper.make_node("Min", [out, const("hi", big)], ["u2"]))
        out = "u2"
    if np.isfinite(lo).any():
        small = np.where(np.isfinite(lo), lo, -np.finfo(dt).max)
        nodes.append(helper.make_node("Max", [out, const("lo", small)], ["u3"]))
        out = "u3"
    nodes.append(helper.make_node("Identity", [out], ["u"]))
    graph = helper.make_graph(
        nodes, f"e2eqp_{meta['spec']['name']}",
        [helper.make_tensor_value_info("obs", et, ["M", n_obs])],
        [helper.make_tensor_value_info("u", et, ["M", nu])], init)
    model = helper.make_model(graph, producer_name="e2eqp export", opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = min(model.ir_version, 8)
    model.doc_string = (f"e2eqp {meta['structure']} policy of spec `{meta['spec']['name']}` (run {meta['run']['path']}); "
                        f"obs = {', '.join(meta['names']['observation'])}; u = {', '.join(meta['names']['input'])}")
    for k, v in (("format", meta["format"]), ("version", str(meta["version"])), ("spec", meta["spec"]["name"])):
        e = model.metadata_props.add()
        e.key, e.value = k, v
    onnx.checker.check_model(model)
    return model


def write(export: dict, path: Path, float32: bool = False) -> Path:
    import onnx

    onnx.save(build_model(export, float32), str(path))
    return Path(path)


def session(path: Path):
    try:
        import onnxruntime as ort
    except ImportError:
        raise SpecError("checking an ONNX export needs onnxruntime: pip install 'e2eqp-cli[export]'") from None
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


class OnnxController:
    """onnxruntime as a controller (no estimator: the projection/mlp policies see the state)."""

    def __init__(self, path: Path):
        self.s = session(path)

    def policy(self, obs):
        return self.s.run(["u"], {"obs": np.asarray(obs, np.float64)[None]})[0][0], 0

    def init(self, meas):
        pass

    def step(self, meas):
        return self.policy(meas)



