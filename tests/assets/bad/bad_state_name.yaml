name: bad_state
plant: {kind: double_integrator}
initial_state:
  states: {pos: {normal: [0, 1]}}
policy: {structure: mpc}
objective: {horizon: 10}
