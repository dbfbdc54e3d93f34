# The paper's §IV-C baseline (10 cm): offset-free MPC on the linear hover model with costs from
# Bryson's rule, Q = diag(1/Δx²), R = diag(1/Δu²), for the allowed deviations
#   position 0.10 m, velocity 0.5 m/s, roll/pitch 0.2 rad (11.5°), thrust 0.1 N (1/3 of the weight),
# and a hand-chosen disturbance observer: L_c = [1, 1, 1] (the paper's), L_x = [0.5 I; 2 I].
# Not trained: `e2eqp eval specs/quadrotor_bryson10.yaml` runs it as it is.
name: quadrotor_bryson10
description: Quadrotor under a 5 m/s crosswind, Bryson-rule MPC (10 cm), fixed Luenberger gains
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
    Q: [100.0, 100.0, 100.0, 4.0, 4.0, 4.0]   # bryson_weights([0.1]*3 + [0.5]*3, ...)
    R: [25.0, 25.0, 100.0]                    # bryson_weights(..., [0.2, 0.2, 0.1])
    P: dare
  input_bounds: {from_plant: true}            # |φ|, |θ| ≤ 25°, 0 ≤ T ≤ 0.6 N
  reference: [1.9, 0.0, 0.0, 0.0, 0.0, 0.0]   # the target 1.9 m downstream
  disturbance_input: true                     # offset-free: ĉ (m/s²) enters through E = [0; dt·I]
  learn: []
estimator:
  kind: luenberger
  L_x: [0.5, 2.0]           # [0.5 I; 2 I]: position and velocity corrections per metre of innovation
  L_c: [1.0, 1.0, 1.0]      # the paper's fixed disturbance gain
  learn: false
  measurement_noise: 0.002  # motion capture, 2 mm std per axis
objective:
  horizon: 180              # 4 s (evaluation: 8 s)
  loss:
    kind: quadratic
    Q: [1.0, 1.0, 1.0, 0.01, 0.01, 0.01, 0.0, 0.0, 0.0]   # dominated by position error
    R: [0.01, 0.01, 0.1]
    reference: [1.9, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    input_reference: operating_point
    scale: 0.0222           # dt: the loss is ∫ ‖p − p*‖² dt (m²·s)
train:
  iterations: 0             # not trained; the final-loss batch below only records J
  rollouts: 8
eval:
  fleet: 5                  # five trials, as the paper
  seed: 2024
  horizon: 360              # 8 s
  disturbance: {kind: wind, speed: 5.0, direction: 0.0, gust_std: 0.3, gust_tau: 0.5}   # the fan: 5 m/s along +x
  metrics: [tracking]
log:
  rollouts: 5
  every: 50
