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
  horizon: 100                 # training episodes cut at 5 s (the swing-up is decided in them); eval: full 200
  loss: {kind: return, scale: 0.001}
  over_disturbances: mean
  over_plants: mean
# 250 iterations × (1 + 2·24) θ × 8 episodes × 100 steps = 9.8 M environment steps, about 5 min
# of one core. With 3 episodes per θ, training seed 2 learned to pump one way only (episodes
# starting on the other side took a swing more: −210); 8 episodes make every ranking see both
# sides (bench/blackbox.md). A first setting (200-step episodes, 16 pairs, σ 0.05, lr 0.03,
# 150 iterations, 4 episodes) reached only −668.
train:
  iterations: 250
  rollouts: 8                  # episodes per perturbed θ (the same 8 reset seeds for all of them)
  optimizer: adam
  lr: 0.05
  grad_clip: null
  gradient: {kind: es, pairs: 24, sigma: 0.1, shaping: rank}
  checkpoint_every: 25
eval:
  fleet: 100                   # 100 seeded evaluation episodes
  seed: 12345
  horizon: 200                 # full episodes
  metrics: [return]
log: {rollouts: 4, every: 50, signals: [state, input, qp, loss]}
