name: bad_type
plant: {kind: double_integrator}
policy:
  structure: mpc
  horizon: ten
objective: {horizon: 10}
