name: bad_horizon
plant: {kind: double_integrator}
policy: {structure: mpc}
objective:
  horizon: -5
