"""The learned parameters θ of a run in readable form (`analyze.readable_parameters`; the
weight matrices as the QP uses them, λ's as values), re-exported by `e2eqp_cli.analyze`."""

from __future__ import annotations

import numpy as np
import torch


def readable_parameters(exp) -> dict[str, dict]:
    """θ as the policy uses it, by name: {"value": nested list, "learned": bool, "note": str}.

    PD weights appear as their matrix W (with `diag` when diagonal), `log_*` scalars as their
    exponential, everything else as it is. Fixed weights are listed too (learned = False) so
    that a reader sees the whole QP, not just what moved.
    """
    from e2eqp_cli.policies.base import PDWeight

    out: dict[str, dict] = {}
    seen: set[int] = set()
    for root_name, root in (("policy", exp.policy), ("estimator", exp.estimator)):
        for mname, mod in root.named_modules():
            if isinstance(mod, PDWeight):
                W = mod().detach().double().cpu().numpy()
                for p in mod.parameters(recurse=False):
                    seen.add(id(p))
                name = _weight_name(mod, root_name, mname)
                entry = {"learned": bool(mod.learned), "shape": list(W.shape)}
                if np.allclose(W, np.diag(np.diag(W))):
                    entry["diag"] = np.diag(W).tolist()
                else:
                    entry["value"] = W.tolist()
                entry["note"] = (
                    f"W = diag(exp ℓ), {mod.parametrization}"
                    if mod.learned and mod.parametrization == "log_diag"
                    else "W = LLᵀ (Cholesky)"
                    if mod.learned
                    else "fixed"
                )
                out[name] = entry
        for pname, p in root.named_parameters():
            if id(p) in seen:
                continue
            v = p.detach().double().cpu()
            leaf = pname.rsplit(".", 1)[-1]
            prefix = pname[: -len(leaf)]
            if leaf.startswith("log_"):
                name = f"{root_name}.{prefix}{leaf[4:]}"
                out[name] = {"value": torch.exp(v).tolist(), "learned": bool(p.requires_grad),
                             "shape": list(v.shape), "note": f"exp({leaf})"}
            else:
                name = f"{root_name}.{prefix}{leaf.removesuffix('_param')}"
                out[name] = {"value": v.tolist(), "learned": bool(p.requires_grad), "shape": list(v.shape)}
    return out


def _weight_name(mod, root_name: str, mname: str) -> str:
    what = getattr(mod, "what", "") or ""
    if what.startswith(root_name + "."):
        leaf = what.rsplit(".", 1)[-1]
        return f"{root_name}.{leaf}"
    return f"{root_name}.{mname}"
