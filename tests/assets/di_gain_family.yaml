# A fixed linear gain on a double-integrator family whose input gain reaches 3: stable for
# b ≲ 1.3, unstable beyond (eval must report the diverging part of the fleet).
name: di_gain_family
seed: 0
plant:
  kind: double_integrator
  params: {dt: 0.1}
  randomize: {input_gain: {uniform: [0.5, 3.0]}}
initial_state:
  states: {position: {uniform: [-1, 1]}, velocity: {uniform: [-0.5, 0.5]}}
policy: {structure: linear_gain, K: [[20.0, 14.0]], learn: []}
objective:
  horizon: 300
  loss: {kind: quadratic, Q: 1.0, R: 0.1}
train: {iterations: 0}
eval: {fleet: 200}
log: {rollouts: 0}
