# The paper's §III-B, Fig. 1a (H2 side): learning the unconstrained MPC QP's Q, R, P under an
# H2-type objective (trapezoid-weighted mean of per-frequency squared gains over a sinusoid bank)
# recovers the H2-optimal (LQR) state-feedback gain of the double integrator.
name: di_h2
description: Double integrator, sinusoid disturbance bank, H2-type objective -> K_H2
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
  # 100 transient steps are discarded; the window of 126 = 2·63 steps holds exactly j whole
  # periods of every bank frequency ω_j = jπ/63, so G_j is the steady-state squared gain
  # |T(e^{iω_j})|² up to the (discarded, decayed) transient, and the trapezoid mean over the
  # periodic |T|² is the squared H2 norm to spectral accuracy.
  horizon: 226
  loss: {kind: gain_ratio, Q_e: 1.0, R_e: 1.0, discard: 100}
  over_disturbances: trapezoid_mean
  over_plants: mean
train:
  iterations: 80
  plants: 1
  lr: 0.2
  lr_schedule: cosine
  resample: false            # the bank is deterministic
eval:
  fleet: 64
log:
  rollouts: 2
  every: 50
