name: di_lmi
plant:
  kind: double_integrator
  randomize: {input_gain: {uniform: [0.7, 1.3]}, damping: {uniform: [0, 0.5]}}
policy: {structure: linear_gain, K: lmi}
objective: {horizon: 10, loss: {kind: gain_ratio}}
train: {iterations: 0}
