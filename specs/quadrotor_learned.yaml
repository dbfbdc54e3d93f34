# The paper's §IV-C learned policy: the same offset-free MPC and disturbance observer as the
# Bryson baselines, started from the 10 cm baseline's costs and gains, with Q, R, P (MPC) and
# L_x, L_c (observer, full matrices) learned end to end through differentiable closed-loop
# rollouts under randomized wind (magnitude 3-6 m/s, any heading, OU gust), loss dominated by the
# position error to the target. Evaluated in the fan's wind like the baselines.
name: quadrotor_learned
description: Quadrotor under a 5 m/s crosswind, MPC costs and Luenberger gains learned end to end
seed: 0
plant:
  kind: quadrotor           # Crazyflie-like, m = 0.032 kg, k_d = 0.01 N·s/m, τ_att = 0.05 s, τ_T = 0.03 s
  params: {substeps: 4}     # RK4 at 180 Hz inside the 45 Hz control period
initial_state:              # hover at the start, 0.5 m downstream of the fan (fan at p_x = −0.5 m)
  operating_point: hover
  states: {px: {uniform: [-0.03, 0.03]}, py: {uniform: [-0.03, 0.03]}}
disturbance:                # training-like wind: random magnitude and heading, OU gust
  kind: wind
  speed: {uniform: [3.0, 6.0]}
  direction: {uniform: [-3.14159, 3.14159]}
  gust_std: 0.3
  gust_tau: 0.5
policy:
  structure: mpc
  horizon: 15               # 0.33 s at 45 Hz
  model: {source: plant, operating_point: hover, reduced: hover}   # x = [p, v], u = [φ, θ, T − m g]
  cost:
    Q: [100.0, 100.0, 100.0, 4.0, 4.0, 4.0]   # initial: the 10 cm Bryson weights
    R: [25.0, 25.0, 100.0]
    P: dare                                   # initial DARE solution, learned through its Cholesky factor
  input_bounds: {from_plant: true}            # |φ|, |θ| ≤ 25°, 0 ≤ T ≤ 0.6 N
  reference: [1.9, 0.0, 0.0, 0.0, 0.0, 0.0]   # the target 1.9 m downstream
  disturbance_input: true                     # offset-free: ĉ (m/s²) enters through E = [0; dt·I]
  learn: [Q, R, P]
estimator:
  kind: luenberger
  L_x: [0.5, 2.0]           # initial [0.5 I; 2 I] (the baselines'), then a learned 6×3 matrix
  L_c: [1.0, 1.0, 1.0]      # initial I, then a learned 3×3 matrix
  learn: true
  measurement_noise: 0.002  # motion capture, 2 mm std per axis
objective:
  horizon: 180              # 4 s of training rollout (evaluation: 8 s)
  loss:
    kind: quadratic
    Q: [1.0, 1.0, 1.0, 0.01, 0.01, 0.01, 0.0, 0.0, 0.0]   # dominated by position error
    R: [0.01, 0.01, 0.1]
    reference: [1.9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    input_reference: operating_point
    scale: 0.0222           # dt: the loss is ∫ ‖p − p*‖² dt (m²·s)
train:
  iterations: 30
  plants: 1
  rollouts: 8               # wind draws per iteration
  lr: 0.05
  grad_clip: 10.0
  checkpoint_every: 10
eval:
  fleet: 5                  # five trials, as the paper
  seed: 2024
  horizon: 360              # 8 s
  disturbance: {kind: wind, speed: 5.0, direction: 0.0, gust_std: 0.3, gust_tau: 0.5}   # the fan: 5 m/s along +x
  metrics: [tracking]
log:
  rollouts: 5
  every: 50
