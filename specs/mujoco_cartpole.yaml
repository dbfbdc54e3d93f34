# Issue 18: a MuJoCo cart-pole (specs/models/cartpole.xml, stepped by MuJoCo: no derivatives)
# whose pole mass is randomized over [0.05, 1.0] kg (nominal 0.2). The MPC predicts with the
# finite-difference linearization of the black box at upright with the NOMINAL pole mass; its
# weights Q, R are tuned by antithetic ES over the randomized family, with the CVaR of the
# worst quarter of plant instances as the objective. `e2eqp eval` compares on a 256-instance fleet;
# `--untrained` evaluates the untuned MPC (Q = I, R = 1) on the same fleet.
name: mujoco_cartpole
description: MuJoCo cart-pole, randomized pole mass, MPC Q/R tuned by ES over the family
seed: 0
plant:
  kind: mujoco
  model: models/cartpole.xml
  frame_skip: 2                          # dt = 0.02 s (timestep 0.01 s, RK4)
  randomize:
    pole_mass: {uniform: [0.05, 1.0]}    # kg
initial_state:
  operating_point: upright               # a keyframe of the model
  states:
    slider: {uniform: [-0.5, 0.5]}
    hinge: {uniform: [-0.25, 0.25]}
    slider_dot: {uniform: [-0.3, 0.3]}
    hinge_dot: {uniform: [-0.3, 0.3]}
policy:
  structure: mpc
  horizon: 25
  model: {source: plant, operating_point: upright}
  cost: {Q: [1.0, 1.0, 1.0, 1.0], R: 1.0, P: dare}
  input_bounds: {from_plant: true}
  learn: [Q, R]
objective:
  horizon: 150                           # 3 s
  loss:
    kind: quadratic
    Q: [1.0, 10.0, 0.1, 0.5]
    R: 0.001
    wrap: [hinge]
  over_disturbances: mean
  over_plants: {kind: cvar, alpha: 0.25}
train:
  iterations: 40
  plants: 16                             # pole masses drawn per iteration
  rollouts: 1
  optimizer: adam
  lr: 0.1
  grad_clip: null
  gradient: {kind: es, pairs: 6, sigma: 0.15, shaping: rank}
  checkpoint_every: 10
eval:
  fleet: 256
  seed: 12345
  horizon: 250                           # 5 s
log: {rollouts: 4, every: 20}
