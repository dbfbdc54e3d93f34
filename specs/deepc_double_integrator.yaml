# Issue 10: black-box QP policy. DeePC (Coulson, Lygeros, Dörfler 2019; paper §III-C) on the
# double integrator treated as unknown: the policy sees the last T_ini inputs and noisy outputs
# (estimator: history), its QP is built from Hankel matrices of one exciting experiment
# (PRBS, 120 samples, same noise on y), and Q, R, λ_g, λ_y are learned end to end through
# differentiable closed-loop rollouts of the true plant. Regulation to the origin from rest at
# a sampled position (a plant at rest gives a history consistent with the data).
name: deepc_double_integrator
description: DeePC on the double integrator with measurement noise, learned Q, R, lambda_g, lambda_y
seed: 0
plant:
  kind: double_integrator
  params: {dt: 0.1}
initial_state:
  states: {position: {uniform: [-1.0, 1.0]}, velocity: 0.0}
policy:
  structure: deepc
  T_ini: 3
  horizon: 10
  data: {length: 120, excitation: prbs, amplitude: 1.0, noise_std: 0.02, seed: 0}
  # hand-picked start (the literature's defaults): Q = I on outputs, R small, λ_g = 1e2, λ_y = 1e5
  Q: 1.0
  R: 0.1
  lambda_g: 100.0
  lambda_y: 1.0e5
  learn: [Q, R, lambda_g, lambda_y]
estimator: {kind: history, T_ini: 3, measurement_noise: 0.02}
objective:
  horizon: 50                # 5 s
  loss: {kind: quadratic, Q: 1.0, R: 0.1}
  over_disturbances: mean
  over_plants: mean
train:
  iterations: 60
  plants: 1
  rollouts: 32
  lr: 0.1
  checkpoint_every: 20
eval:
  fleet: 256
  seed: 12345
log:
  rollouts: 2
  every: 30
