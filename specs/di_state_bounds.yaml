# A hard state bound: the double-integrator MPC keeps |position| ≤ 1 on every predicted step
# (policy.state_bounds.kind: hard, no slack) with |u| ≤ 1, learning Q, R, P from random initial
# states. The initial set (|p| ≤ 0.8, |v| ≤ 0.5) is inside the set from which |u| ≤ 1 can stop
# the mass before |p| = 1 (discrete stopping distance v²/2 + v·dt/2 ≤ 0.15), so every QP along a
# rollout stays feasible; `bench/state_bounds.py` checks the bound on every rollout of the eval fleet and
# reports any violation. The QPs have 10 variables and 40 general rows (G dense in the
# position rows): they take the compiled dual active-set path.
name: di_state_bounds
description: Double integrator, |u| <= 1, hard |position| <= 1 on every predicted step, learned Q, R, P
seed: 0
plant:
  kind: double_integrator
  params: {dt: 0.1}
initial_state:
  states:
    position: {uniform: [-0.8, 0.8]}
    velocity: {uniform: [-0.5, 0.5]}
disturbance: {kind: none}
policy:
  structure: mpc
  horizon: 10
  model: {source: plant, operating_point: origin}
  cost: {Q: [1.0, 1.0], R: 1.0, P: [1.0, 1.0]}
  learn: [Q, R, P]
  input_bounds: {lo: [-1.0], hi: [1.0]}
  state_bounds: {states: [position], lo: [-1.0], hi: [1.0], kind: hard}
objective:
  horizon: 60
  loss: {kind: quadratic, Q: 1.0, R: 1.0}
  over_disturbances: mean
  over_plants: mean
train:
  iterations: 30
  plants: 1
  rollouts: 64
  lr: 0.1
  lr_schedule: cosine
eval:
  fleet: 256
log:
  rollouts: 2
  every: 50
