# The paper's §IV-B (Fig. cartpole-phase): CartPole swing-up with the projection QP
#   z* = argmin_{z≥0} ½‖z − (W1 φ(x) + b1)‖²,  u = s·(W2 z* + b2),   θ = {W1, b1, W2, b2},
# solved by the QP solver (not by relu). Same layout, loss, curriculum and seed as
# cartpole_relu.yaml; only `structure` (and the name) differ.
name: cartpole_projection
description: CartPole swing-up from hanging, projection QP policy (≡ one-hidden-layer ReLU), solved by solve_qp
seed: 0
plant:
  kind: cartpole
  params: {dt: 0.05, force_max: 20.0, substeps: 1}   # s; N; one RK4 step per period (training speed)
initial_state:                            # training: anywhere on the circle, so short rollouts see every phase of the swing
  operating_point: down
  states:
    p: {uniform: [-1.0, 1.0]}
    p_dot: {uniform: [-1.0, 1.0]}
    theta: {uniform: [-3.14159, 3.14159]}
    theta_dot: {uniform: [-3.0, 3.0]}
policy:
  structure: projection
  hidden: 32
  features: [p, p_dot, sin(theta), cos(theta), theta_dot]
  init_scale: 0.5
  output_scale: 10.0
  input_bounds: {from_plant: true}
objective:
  horizon: 80
  loss:
    kind: quadratic
    reference: [0.0, 0.0, 3.141592653589793, 0.0]   # upright
    wrap: [theta]
    Q: [0.5, 0.05, 5.0, 0.05]
    R: 0.001
    terminal: dare
    terminal_operating_point: upright
    terminal_gate: 0.5                    # rad: the LQR cost-to-go only near upright
  over_disturbances: mean
  over_plants: mean
# Training as the paper: B = 128 rollouts, short horizons (a curriculum 1 s -> 2 s -> 4 s), the
# DARE cost-to-go of the upright linearization when the terminal angle is within 0.5 rad. With
# lr 0.01 (300 iterations) no rollout near hanging was upright after 10 s; lr 0.03 swings up from
# about iteration 200 (success 1.0 on a 200-IC check). No restarts are needed with seed 0.
train:
  iterations: 400
  rollouts: 128
  lr: 0.03
  lr_schedule: cosine
  grad_clip: 10.0
  curriculum: {horizons: [20, 40, 80], iterations: [100, 100, 200]}   # 1 s, 2 s, 4 s
  checkpoint_every: 50
eval:
  fleet: 1000
  seed: 12345
  horizon: 200                            # 10 s
  initial_state:                          # near hanging
    operating_point: down
    states:
      p: {uniform: [-0.1, 0.1]}
      p_dot: {uniform: [-0.1, 0.1]}
      theta: {uniform: [-0.2, 0.2]}
      theta_dot: {uniform: [-0.2, 0.2]}
  metrics: [cartpole_upright]
log: {rollouts: 4, every: 100}
