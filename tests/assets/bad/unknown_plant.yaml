name: bad_plant
plant:
  kind: duble_integrator
policy: {structure: mpc}
objective: {horizon: 10}
