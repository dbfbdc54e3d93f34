# The task of specs/gym_pendulum.yaml trained the other way (issue 18, bench/blackbox.md): the same
# projection QP, the same observation features, the same cost, but with ANALYTIC gradients
# through our differentiable model of Pendulum-v1 (e2eqp_cli/plants/pendulum.py, the same
# discrete dynamics). Initial states as the environment's reset: θ ~ U[−π, π], θ̇ ~ U[−1, 1].
# A trained checkpoint drops into the gymnasium spec (same θ layout) to be scored on Gymnasium.
name: pendulum_projection
description: Projection QP swung up with analytic gradients through our model of Pendulum-v1
seed: 0
plant:
  kind: pendulum
initial_state:
  operating_point: upright
  states:
    theta: {uniform: [-3.141592653589793, 3.141592653589793]}
    theta_dot: {uniform: [-1.0, 1.0]}
policy:
  structure: projection
  hidden: 16
  features: [cos(theta), sin(theta), theta_dot]
  init_scale: 0.5
  output_scale: 2.0
  input_bounds: {from_plant: true}
objective:
  horizon: 100                   # as gym_pendulum: 5 s training episodes, full 200-step evaluation
  loss:
    kind: quadratic
    Q: [1.0, 0.1]                # Pendulum-v1's reward: −(θ² + 0.1 θ̇² + 0.001 u²)
    R: 0.001
    wrap: [theta]
    scale: 0.001
  over_disturbances: mean
  over_plants: mean
# lr 0.03 reached a training return of about −140 (100 steps) by iteration 100 and then diverged
# (−580 at the end); lr 0.01 is slower and stays (bench/blackbox.md).
train:
  iterations: 250
  rollouts: 32
  lr: 0.01
  grad_clip: 10.0
  curriculum: {horizons: [25, 50, 100], iterations: [50, 50, 150]}
  checkpoint_every: 25
eval:
  fleet: 100
  seed: 12345
  horizon: 200
log: {rollouts: 4, every: 50}
