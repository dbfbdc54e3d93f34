# The paper's §III-B, Fig. 1b: model uncertainty only. Closed-loop quadratic cost per plant from
# sampled initial states, ρ_w = mean over the initial states, ρ_p = entropic risk over a grid of
# the plant family b ∈ [0.7, 1.3], c ∈ [0, 0.5]:  L_β = (1/β) log (1/N) Σ_i exp(β J_i).
# β → 0 is the mean plant cost (domain randomization), β → ∞ the worst plant (robust design);
# the sweep traces the average- vs worst-case Pareto front (J_i here are ≈ 9–17).
name: di_entropic
description: Double integrator family, quadratic cost from random initial states, entropic risk over plants
seed: 0
plant:
  kind: double_integrator
  params: {dt: 0.1}
  randomize:
    input_gain: {uniform: [0.7, 1.3]}
    damping: {uniform: [0.0, 0.5]}
  sampling: grid             # 3×3 grid of the family, vertices included
initial_state:
  common: true               # the same initial states on every plant: J_i differ by the plant only
  states:
    position: {uniform: [-1.0, 1.0]}
    velocity: {uniform: [-1.0, 1.0]}
disturbance: {kind: none}
policy:
  structure: mpc
  horizon: 10
  model: {source: plant, operating_point: origin}   # the nominal plant
  cost: {Q: [1.0, 1.0], R: 1.0, P: [1.0, 1.0]}
  learn: [Q, R, P]
objective:
  horizon: 80                # 8 s: the slowest closed loop here decays as 0.95^k
  loss: {kind: quadratic, Q: 1.0, R: 1.0}
  over_disturbances: mean    # over the initial states of one plant
  over_plants: {kind: entropic, beta: 1.0}
train:
  iterations: 60
  plants: 3
  rollouts: 16               # initial states per plant, one fixed set (resample: false)
  lr: 0.1
  lr_schedule: cosine
  resample: false
eval:
  fleet: 256
log:
  rollouts: 2
  every: 50
sweep:
  path: objective.over_plants.beta
  values: [0.01, 0.3, 1.0, 3.0, 10.0]
