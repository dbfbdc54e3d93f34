# A small constrained MPC on the double integrator: regulate from dispersed initial states with
# |u| <= 1; Q, R, P learned. Used by the training tests.
name: di_mpc
seed: 0
plant: {kind: double_integrator, params: {dt: 0.1}}
initial_state:
  states: {position: {uniform: [-2, 2]}, velocity: {uniform: [-1, 1]}}
policy:
  structure: mpc
  horizon: 10
  cost: {Q: [0.1, 0.1], R: 10.0, P: [0.1, 0.1]}
  input_bounds: {lo: [-1.0], hi: [1.0]}
  learn: [Q, R, P]
objective:
  horizon: 40
  loss: {kind: quadratic, Q: [1.0, 0.1], R: 0.01}
train: {iterations: 40, rollouts: 64, lr: 0.1}
log: {rollouts: 2, every: 20}
eval: {fleet: 256}
