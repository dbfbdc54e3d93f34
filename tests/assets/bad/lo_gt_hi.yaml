name: bad_dist
plant:
  kind: double_integrator
  randomize:
    input_gain: {uniform: [1.3, 0.7]}
policy: {structure: mpc}
objective: {horizon: 10}
