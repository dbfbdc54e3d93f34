# Model-based baseline for deepc_msd: the condensed MPC QP on the linearization at the origin
# (the true linear part: m ẍ = −k x − c ẋ + u), given the true state; same output weight,
# R and horizon, terminal weight P = Q. Not trained.
name: deepc_msd_mpc
description: MPC on the mass-spring-damper's linearization at the origin (baseline of deepc_msd)
seed: 0
plant:
  kind: mass_spring_damper
  params: {dt: 0.1, mass: 1.0, stiffness: 1.0, cubic_stiffness: 0.5, damping: 0.2}
initial_state:
  states: {position: {uniform: [-2.0, 2.0]}, velocity: 0.0}
policy:
  structure: mpc
  horizon: 12
  model: {source: plant, operating_point: origin}
  cost: {Q: [1.0, 1.0e-9], R: 0.1, P: Q}
  learn: []
objective:
  horizon: 60
  loss: {kind: quadratic, Q: [1.0, 0.0], R: 0.1}
train:
  iterations: 0
eval:
  fleet: 256
  seed: 12345
log:
  rollouts: 0
