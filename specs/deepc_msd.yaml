# Issue 10: black-box QP policy on a nonlinear plant. DeePC on the hardening (Duffing)
# mass-spring-damper m ẍ = −k x − k₃ x³ − c ẋ + u, y = x (position only), treated as unknown:
# the Hankel matrices come from one PRBS experiment of 150 samples (amplitude 2 N, so the data
# reaches the cubic regime), the policy sees the last T_ini = 4 inputs and positions, and
# Q, R, λ_g, λ_y are learned end to end through rollouts of the true nonlinear plant.
# Regulation to the origin from rest at positions up to ±2 m (k₃x³ = 4 N vs k x = 2 N there).
name: deepc_msd
description: DeePC on the nonlinear mass-spring-damper, learned Q, R, lambda_g, lambda_y
seed: 0
plant:
  kind: mass_spring_damper
  params: {dt: 0.1, mass: 1.0, stiffness: 1.0, cubic_stiffness: 0.5, damping: 0.2}
initial_state:
  states: {position: {uniform: [-2.0, 2.0]}, velocity: 0.0}
policy:
  structure: deepc
  T_ini: 4
  horizon: 12
  data: {length: 150, excitation: prbs, amplitude: 2.0, noise_std: 0.0, seed: 0}
  # hand-picked start (the literature's defaults): Q = I on outputs, R small, λ_g = 1e2, λ_y = 1e5
  Q: 1.0
  R: 0.1
  lambda_g: 100.0
  lambda_y: 1.0e5
  learn: [Q, R, lambda_g, lambda_y]
estimator: {kind: history, T_ini: 4, measurement_noise: 0.0}
objective:
  horizon: 60                # 6 s
  loss: {kind: quadratic, Q: [1.0, 0.0], R: 0.1}   # output (position) regulation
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
