name: di_projection
seed: 1
plant: {kind: double_integrator, params: {dt: 0.1}}
initial_state:
  states: {position: {uniform: [-1, 1]}, velocity: {uniform: [-0.5, 0.5]}}
policy: {structure: projection, hidden: 8, init_scale: 0.5}
objective:
  horizon: 30
  loss: {kind: quadratic, Q: 1.0, R: 0.1}
train: {iterations: 20, rollouts: 32, lr: 0.02, checkpoint_every: 5}
log: {rollouts: 2, every: 5}
eval: {fleet: 64}
