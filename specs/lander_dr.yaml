# The paper's §IV-A (Fig. "landing success"): a constrained MPC on the lander's rigid body
# (y, z, φ), tuned end to end on the full plant with a fuel-slosh pendulum ψ. This spec is the
# DOMAIN-RANDOMIZED controller: trained over a distribution of slosh mass, pendulum length and
# damping ratio. `lander_nominal.yaml` extends this file and only empties `plant.randomize` (and the name).
#
# Scenario (reusable lunar lander, propellant fraction 0.5 at touchdown): terminal descent from
# 30–50 m CoM altitude, up to ±20 m off target, with dispersed velocities and attitude. The plant
# has a ground: touchdown is the first instant the lower footpad (2 m below the CoM, 1.5 m to the
# side) reaches z = 0 (interpolated within the step); the engine is cut and the vehicle rests
# there. The MPC aims the CoM at z = 0, 2 m below its standing height, so no descent stalls above
# the pad; T = 20 s (200 steps of 0.1 s) is the time by which it must be down. Reaching the target
# needs tilting: pitch manoeuvres excite the slosh (√(g/l₃) = 1.8 rad/s for the isolated pendulum;
# the coupled mode is about 1.5× that for m_f = m₁), near the attitude loop's bandwidth.
#
# Mass model: the total mass (2000 kg) is known — a gauged propellant load — and the slosh-mass
# draw only decides how much of it sloshes (`fixed_total_mass: true`, m₁ = 2000 kg − m_f). The
# alternative, dry mass fixed so that a slosh-mass draw is also a ±25 % total-mass error the
# rigid MPC (built at 2000 kg, no integral action) does not know, is run by `e2eqp reproduce` as
# the variant `--set plant.params.fixed_total_mass=false` (it mostly measures the altitude loop's
# mass mismatch, not slosh). No tilt limit in the MPC: the report gives the peak tilt.
name: lander_dr
description: Lunar lander with fuel slosh, rigid-body MPC, domain-randomized slosh model
seed: 0
plant:
  kind: lander
  params:                       # every value in SI units (see `e2eqp validate --explain`)
    dry_mass: 1000.0            # kg, m1: structure, engine, payload, non-sloshing propellant
    inertia: 1500.0             # kg·m², J: pitch inertia of the rigid body about its CoM
    slosh_mass: 1000.0          # kg, m_f: sloshing propellant (fraction 0.5 of 2000 kg)
    thrust_arm: 1.5             # m, l1: CoM to engine gimbal along the body axis
    slosh_hinge: 0.3            # m, l2: CoM to slosh pendulum hinge along the body axis
    slosh_length: 0.5           # m, l3: pendulum length (ω_n = √(g/l3) = 1.80 rad/s)
    slosh_damping_ratio: 0.05   # –, ζ: baffled tank
    gravity: 1.62               # m/s², Moon
    thrust_min: 800.0           # N, engine lit throughout (hover thrust 3240 N)
    thrust_max: 8000.0          # N, thrust-to-weight 2.5
    gimbal_max: 0.17453292519943295   # rad (10°)
    dt: 0.1                     # s, control period
    substeps: 2                 # RK4 sub-steps per control period (50 ms; ω·h ≤ 0.17 for l3 ≥ 0.15 m)
    ground_contact: true        # the pad: touchdown (lowest footpad at z = 0) ends the flight, engine cut
    leg_height: 2.0             # m, footpads below the CoM (CoM altitude 2 m when standing upright)
    leg_span: 1.5               # m, footpads either side of the body axis
    fixed_total_mass: true      # total 2000 kg known (gauged); the slosh draw moves mass between m1 and m_f
  randomize:                    # DR: per plant instance (the evaluation fleet's dispersion is wider)
    slosh_mass: {uniform: [700.0, 1300.0]}         # kg (propellant fraction 0.41–0.57)
    slosh_length: {uniform: [0.25, 1.0]}           # m (ω_n 2.55–1.27 rad/s)
    slosh_damping_ratio: {uniform: [0.01, 0.15]}   # –
initial_state:                  # about hover (all zero) plus these draws
  operating_point: hover
  states:
    y: {uniform: [-20.0, 20.0]}         # m, horizontal offset from the target
    z: {uniform: [30.0, 50.0]}          # m, altitude
    phi: {uniform: [-0.05, 0.05]}       # rad (±2.9°)
    y_dot: {uniform: [-2.0, 2.0]}       # m/s
    z_dot: {uniform: [-3.0, -1.0]}      # m/s, descending
    phi_dot: {uniform: [-0.02, 0.02]}   # rad/s
policy:
  structure: mpc
  horizon: 10                   # N steps (1 s); the learned P carries the cost beyond
  model: {source: plant, reduced: rigid, operating_point: hover}   # 6 rigid states, u_op = hover thrust
  cost:                         # initial weights (Bryson-like), model states [y, z, φ, ẏ, ż, φ̇]
    Q: [0.01, 0.01, 10.0, 0.1, 0.1, 1.0]
    R: [1.0e-7, 10.0]           # per N² and per rad²
    P: dare
  input_bounds: {from_plant: true}   # 800 ≤ F ≤ 8000 N, |δ| ≤ 10°: hard constraints in the QP
  learn: [Q, R, P]
objective:
  horizon: 200                  # T: 20 s; a vehicle still flying at T is counted (landed = 0)
  loss:                         # the same for both controllers: precision and a soft touchdown
    kind: touchdown             # terms at the touchdown state (masked event form, plants/touchdown.py)
    target: 0.0                 # m, landing target y
    position: 1.0               # 1/m²: (1 m)⁻²
    vertical_speed: 1.0         # s²/m²: (1 m/s)⁻²
    horizontal_speed: 4.0       # s²/m²: (0.5 m/s)⁻²
    tilt: 100.0                 # 1/rad²: (0.1 rad)⁻²
    tilt_rate: 25.0             # s²/rad²: (0.2 rad/s)⁻²
    not_landed: 100.0           # 1/m²: footpad altitude at T of a vehicle still flying ((0.1 m)⁻²: it must land)
    Q: [0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0]   # running tilt cost while airborne (per step)
    R: [1.0e-9, 0.01]            # control effort (fuel, gimbal activity) about hover, per step
    input_reference: operating_point
  over_disturbances: mean
  over_plants: mean
train:                          # the same for both controllers
  iterations: 100             # from the validation curves (results/REPORT.md, lander_validation.png): at a constant
  plants: 16                  # lr 0.1 the fixed-batch loss stops falling by ~60-90 iterations and then only
  rollouts: 1                 # fluctuates (θ random-walks on the batch noise, worst fleet error 0.2-0.7 m);
  lr: 0.1                     # the cosine decay over 100 iterations settles it (nominal: fixed-batch loss
  lr_schedule: cosine         # 0.488, 0.492, 0.467, 0.493, 0.467 at 60..100)
  checkpoint_every: 20
eval:
  fleet: 1000
  seed: 2024
  randomize:                    # the fleet: slosh dispersion wider than lander_dr's training one
    slosh_mass: {uniform: [500.0, 1500.0]}
    slosh_length: {uniform: [0.15, 1.2]}
    slosh_damping_ratio: {uniform: [0.0, 0.25]}
  initial_state:                # same as training's
    operating_point: hover
    states:
      y: {uniform: [-20.0, 20.0]}
      z: {uniform: [30.0, 50.0]}
      phi: {uniform: [-0.05, 0.05]}
      y_dot: {uniform: [-2.0, 2.0]}
      z_dot: {uniform: [-3.0, -1.0]}
      phi_dot: {uniform: [-0.02, 0.02]}
  metrics: [landing]
  radii: [0.1, 0.2, 0.5, 1, 2, 5, 10]
log:
  rollouts: 4
  every: 60
  signals: [state, input, qp, loss, pose]
