name: bad_dt
plant:
  kind: double_integrator
  params: {dt: -0.1}
policy: {structure: mpc}
objective: {horizon: 10}
