# The paper's §III-B, Fig. 1c: plant uncertainty and the disturbance bank together,
# ρ_w = max_j, ρ_p = max_i  ->  L_rob = max_i max_j G_ij, a sampled worst-case H∞ objective over
# the plant family b ∈ [0.7, 1.3] (input gain), c ∈ [0, 0.5] (damping). Compared in the report
# with the common-Lyapunov LMI design (certified bound and true worst case), the nominal H∞ gain
# and K_H2, all by their true worst-case H∞ norm over a 41×41 grid of the family.
name: di_robust_hinf
description: Double integrator family × sinusoid bank, max-max objective -> sampled worst-case H∞
seed: 0
plant:
  kind: double_integrator
  params: {dt: 0.1}          # s; A = [[1, dt], [0, 1 − c dt]], B = b [dt²/2, dt], Bw = [dt²/2, dt]
  randomize:
    input_gain: {uniform: [0.7, 1.3]}
    damping: {uniform: [0.0, 0.5]}
  sampling: grid             # train.plants points per parameter: a 3×3 grid, vertices included
initial_state: {}
disturbance:
  kind: sinusoid_bank
  n_frequencies: 64          # uniform grid ω_j = jπ/63 of [0, π]; the family's worst frequencies
                             # are near ω ≈ 0.06–0.08 (b = 0.7) and at ω = π (b = 1.3, c = 0.5)
  amplitude: 1.0
policy:
  structure: mpc
  horizon: 10
  model: {source: plant, operating_point: origin}   # the nominal plant (b = 1, c = 0)
  cost: {Q: [1.0, 1.0], R: 1.0, P: [1.0, 1.0]}
  learn: [Q, R, P]
objective:
  # discard 200 (slow pole |z| ≈ 0.966), then a window of 126 = 2·63 steps: whole periods of
  # every bank frequency, so G_ij is the steady-state squared gain of plant i at ω_j
  horizon: 326
  loss: {kind: gain_ratio, Q_e: 1.0, R_e: 1.0, discard: 200}
  over_disturbances: max
  over_plants: max
train:
  iterations: 80
  plants: 3
  lr: 0.4
  lr_schedule: cosine
  resample: false
eval:
  fleet: 576
log:
  rollouts: 2
  every: 50
