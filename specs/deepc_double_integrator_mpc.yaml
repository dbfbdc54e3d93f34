# Model-based baseline for deepc_double_integrator: the condensed MPC QP given the true linear
# model and the true state (no noise enters it), same Q, R and horizon, terminal weight P = Q
# (DeePC's cost has no terminal term: its last stage weight is Q). Not trained.
name: deepc_double_integrator_mpc
description: MPC with the true double-integrator model (baseline of deepc_double_integrator)
seed: 0
plant:
  kind: double_integrator
  params: {dt: 0.1}
initial_state:
  states: {position: {uniform: [-1.0, 1.0]}, velocity: 0.0}
policy:
  structure: mpc
  horizon: 10
  model: {source: plant}
  cost: {Q: 1.0, R: 0.1, P: Q}
  learn: []
objective:
  horizon: 50
  loss: {kind: quadratic, Q: 1.0, R: 0.1}
train:
  iterations: 0
eval:
  fleet: 256
  seed: 12345
log:
  rollouts: 0
