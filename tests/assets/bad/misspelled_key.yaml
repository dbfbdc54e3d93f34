name: bad_key
plant: {kind: double_integrator}
policy: {structure: mpc, horizon: 5}
objective: {horizon: 10}
train:
  iterations: 3
  lrr: 0.1
