# Issue 18: a projection-QP policy trained with ES through Gymnasium's own Pendulum-v1, a black
# box (no model, no derivatives). The observation [cos θ, sin θ, θ̇], the torque bounds ±2 and
# the reward −(θ² + 0.1 θ̇² + 0.001 u²) come from the environment; the loss is the negative
# episode return, reduced over the rollouts of each perturbed θ by the spec's risk operator.
name: gym_pendulum
description: Projection QP (≡ one-hidden-layer ReLU) swung up through Gymnasium Pendulum-v1 by antithetic ES
seed: 0
plant:
  kind: gymnasium
  id: Pendulum-v1
  observation_names: [cos_theta, sin_theta, theta_dot]
  action_names: [torque]
policy:
  structure: projection
  hidden: 16
  init_scale: 0.5
  output_scale: 2.0
  input_bounds: {from_plant: true}
objective:
  horizon: 200                 # one full episode (the registered limit)
  loss: {kind: return, scale: 0.001}
  over_disturbances: mean
  over_plants: mean
train:
  iterations: 150
  rollouts: 4                  # episodes per perturbed θ (the same 4 reset seeds for all of them)
  optimizer: adam
  lr: 0.03
  grad_clip: null
  gradient: {kind: es, pairs: 16, sigma: 0.05, shaping: rank}
  checkpoint_every: 25
eval:
  fleet: 100                   # 100 seeded evaluation episodes
  seed: 12345
  metrics: [return]
log: {rollouts: 4, every: 50, signals: [state, input, qp, loss]}
