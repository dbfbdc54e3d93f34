# The paper's §III-B, Fig. 1a (H∞ side): the unconstrained MPC QP's Q, R, P learned under the
# H∞-type objective max_j G_j over a sinusoid bank approach the minimal H∞ norm γ_min of static
# state feedback. The H∞ optimum is flat (quite different gains have nearly the same norm), so
# the learned gain is judged by its true H∞ norm against γ_min, not by its entries.
name: di_hinf
description: Double integrator, sinusoid disturbance bank, H∞-type objective (max over the bank) -> γ_min
seed: 0
plant:
  kind: double_integrator
  params: {dt: 0.1}          # s; A = [[1, dt], [0, 1]], B = Bw = [dt²/2, dt]
initial_state: {}            # x0 = 0: the response is the disturbance's
disturbance:
  kind: sinusoid_bank
  n_frequencies: 64          # uniform grid ω_j = jπ/63, j = 0..63, of [0, π] rad/sample
  amplitude: 1.0
policy:
  structure: mpc
  horizon: 10
  model: {source: plant, operating_point: origin}
  cost: {Q: [1.0, 1.0], R: 1.0, P: [1.0, 1.0]}
  learn: [Q, R, P]
objective:
  # 200 transient steps are discarded; the window of 126 = 2·63 steps holds exactly j whole
  # periods of every bank frequency ω_j = jπ/63, so G_j is the steady-state squared gain
  # |T(e^{iω_j})|² up to the (discarded, decayed) transient, and the max over the bank is
  # the squared H∞ norm up to the grid spacing π/63. H∞-type gains have a slow closed-loop
  # pole (|z| ≈ 0.966), hence the longer discard.
  horizon: 326
  loss: {kind: gain_ratio, Q_e: 1.0, R_e: 1.0, discard: 200}
  over_disturbances: max
  over_plants: mean
train:
  iterations: 80
  plants: 1
  lr: 0.5                    # the H∞-type gains are far from the initial one (log-weights move ~10)
  lr_schedule: cosine
  resample: false            # the bank is deterministic
eval:
  fleet: 64
log:
  rollouts: 2
  every: 50
