# A fair pair: the constrained MPC and the LQR gain it would be compared with, both held to the
# actuator limit |u| <= 2 N of the mass-spring-damper (the LQR saturates: `msd_lqr_saturated`
# extends this file). Neither is trained: the comparison is of the two laws at the loss's weights.
name: msd_mpc_bounded
description: Mass-spring-damper, |u| <= 2 N, MPC with the loss's weights and the input bound as a QP constraint
seed: 0
plant:
  kind: mass_spring_damper
  params: {dt: 0.1, mass: 1.0, stiffness: 1.0, cubic_stiffness: 0.5, damping: 0.2, force_max: 2.0}
initial_state:
  states: {position: {uniform: [-3.0, 3.0]}, velocity: {uniform: [-1.0, 1.0]}}
policy:
  structure: mpc
  horizon: 15
  model: {source: plant, operating_point: origin}
  cost: {Q: [1.0, 0.1], R: 0.01, P: dare}
  input_bounds: {from_plant: true}
  learn: []
objective:
  horizon: 80
  loss: {kind: quadratic, Q: [1.0, 0.1], R: 0.01}
train:
  iterations: 0
eval:
  fleet: 1000
  seed: 12345
log:
  rollouts: 2
