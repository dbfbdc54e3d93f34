"""§IV-C in simulation: a quadrotor holds a target 1.9 m downstream under a 5 m/s crosswind; the
learned policy tunes the offset-free MPC's Q, R, P and the Luenberger observer's L_x, L_c end to
end, against two Bryson-rule MPCs (10 cm and 5 cm) with L_c = I. Five seeded trials each in the
same wind (eval.disturbance), position error over time, tracking metrics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from e2eqp_cli.experiments.prose import dist, num, threads

NAME = "quadrotor"
TITLE = "Quadrotor under wind: learned MPC costs and disturbance observer vs Bryson baselines (§IV-C)"

CONTROLLERS = (  # label, spec, colour
    ("learned", "quadrotor_learned.yaml", "tab:green"),
    ("Bryson 10 cm", "quadrotor_bryson10.yaml", "tab:blue"),
    ("Bryson 5 cm", "quadrotor_bryson5.yaml", "tab:red"),
)


def _overrides(ctx, spec: str) -> list[str]:
    if not ctx.quick:
        return []
    ov = ["eval.horizon=270", "train.rollouts=4"]
    if spec == "quadrotor_learned.yaml":
        ov += ["train.iterations=4", "objective.horizon=135"]
    return ov


def position_errors(run: Path) -> tuple[np.ndarray, float, dict]:
    """The evaluation trials of a run, rolled out again (same seed as `e2eqp eval`): position
    error norm (T+1, trials), dt, and the per-trial tracking metrics."""
    from e2eqp_cli.assemble import load_trained
    from e2eqp_cli.evaluate import evaluate_experiment, tracking_metrics

    ls, exp = load_trained(Path(run))
    traj, _, _ = evaluate_experiment(exp, fleet=ls.spec.eval.fleet, seed=ls.spec.eval.seed)
    per, _ = tracking_metrics(exp, traj, ls.spec)
    ref = torch.as_tensor(ls.spec.objective.loss.reference[:3], dtype=traj.x.dtype)
    e = (traj.x[:, :, :3] - ref).norm(dim=2).numpy()
    return e, exp.plant.dt, per


def plot(curves: dict, path: Path) -> Path:
    """curves: label -> (e (T+1, trials), dt, colour). Thick mean, thin trials, shaded range."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [3, 2]})
    for label, (e, dt, colour) in curves.items():
        t = np.arange(e.shape[0]) * dt
        for ax in axes:
            ax.fill_between(t, e.min(1), e.max(1), color=colour, alpha=0.15, lw=0)
            ax.plot(t, e, color=colour, alpha=0.35, lw=0.7)
            ax.plot(t, e.mean(1), color=colour, lw=2.5, label=label)
    axes[0].axhline(0.10, color="k", ls=":", lw=0.8)
    axes[0].set(xlabel="time (s)", ylabel="position error ‖p − p*‖ (m)", title="5 m/s crosswind, five trials each")
    axes[0].legend()
    t_end = curves[next(iter(curves))][0].shape[0] * curves[next(iter(curves))][1]
    axes[1].set(xlim=(t_end / 2, t_end), ylim=(1e-3, 0.5), yscale="log", xlabel="time (s)", title="hold (log scale)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _fmt(d: dict, key: str, unit: str, scale: float = 1.0, prec: int = 2) -> str:
    return ", ".join(f"{k} {scale * v[key]:.{prec}f}{unit}" for k, v in d.items())


def reproduce(ctx) -> dict:
    curves, summary = {}, {}
    for label, spec, colour in CONTROLLERS:
        ov = _overrides(ctx, spec)
        run = ctx.train(spec, ov, label=label)
        ev = ctx.evaluate(run, label=label)
        m = ev["metrics"]
        e, dt, _ = position_errors(run)
        curves[label] = (e, dt, colour)
        summary[label] = {
            "settle": m["time_to_10cm"]["mean"], "settle_nan": m["time_to_10cm"]["n_nonfinite"],
            "sse": m["steady_state_error"]["mean"], "rms": m["rms_error"]["mean"],
            "effort": m["control_effort"]["mean"], "settled": ev["experiment"]["fraction_settled_10cm"],
            "bounds": ev["experiment"].get("constraints_held_fraction", float("nan")),
        }
        ctx.log(f"[{label}] settle {summary[label]['settle']:.2f} s, sse {1e3 * summary[label]['sse']:.1f} mm, "
                f"effort {summary[label]['effort']:.3f}")
    fig = plot(curves, ctx.out_dir / "figures" / "quadrotor_wind_error.png")
    L, b10, b5 = (summary[k] for k, _, _ in CONTROLLERS)
    faster = L["settle_nan"] == 0 and L["settle"] < min(b10["settle"], b5["settle"])
    lower = L["sse"] < min(b10["sse"], b5["sse"])
    claims = [
        {"claim": "learned converges faster than both Bryson baselines (time to 10 cm and stay, mean of 5)",
         "paper": "substantially faster", "measured": _fmt(summary, "settle", " s"), "holds": bool(faster)},
        {"claim": "learned has lower steady-state position error (mean over the last 2 s)",
         "paper": "learned ≈ 0, baselines retain a residual", "measured": _fmt(summary, "sse", " mm", 1e3, 1),
         "holds": bool(lower)},
        {"claim": "the 5 cm baseline uses more control effort than the 10 cm one (‖Δu‖₂ over the flight)",
         "paper": "5 cm more aggressive", "measured": _fmt(summary, "effort", "", 1.0, 3),
         "holds": bool(b5["effort"] > b10["effort"])},
    ]
    notes = (
        setting_notes(ctx.load(CONTROLLERS[0][1], _overrides(ctx, CONTROLLERS[0][1])).spec) + " "
        f"RMS error: {_fmt(summary, 'rms', ' m', 1.0, 3)}; runs settled within 10 cm: "
        f"{_fmt(summary, 'settled', '', 1.0, 2)}; input bounds held: {_fmt(summary, 'bounds', '', 1.0, 2)}. "
        + threads()
    )
    return {"figures": [fig], "claims": claims, "notes": notes}


def setting_notes(spec) -> str:
    """The setup sentence of the section, every number from the learned controller's resolved spec."""
    from e2eqp_cli.plants import PLANTS

    par = PLANTS[spec.plant.kind].Params.model_validate(spec.plant.params)
    wind = spec.eval.disturbance or spec.disturbance
    noise = getattr(spec.estimator, "measurement_noise", 0.0)
    ref = spec.policy.reference or [0.0] * 3
    where = spec.initial_state.operating_point or "the origin"
    return (
        f"Simulation, not the hardware: Crazyflie-like point mass (m = {num(par.mass)} kg, k_d = "
        f"{num(par.drag_coefficient)} N·s/m) with first-order attitude (τ = {num(par.attitude_time_constant)} s) and "
        f"thrust ({num(par.thrust_time_constant)} s) lags the MPC does not model, {num(noise * 1e3)} mm mocap noise, "
        f"OU gust ({num(wind.gust_std)} m/s, {num(wind.gust_tau)} s) on a {dist(wind.speed, 'm/s')} wind at heading "
        f"{dist(wind.direction, 'rad')} (0: along +x); start at {where}, target p* = ({', '.join(num(r) for r in ref[:3])}) m. "
        "The MPC is offset-free with a steady-state target (x_s, u_s)(ĉ), so on the linear model every "
        "controller, baselines included, has zero steady-state error under constant wind; residual errors "
        "here come from noise, gust, the unmodelled lags and the observer's speed."
    )
