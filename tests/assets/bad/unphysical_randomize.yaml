name: bad_range
plant:
  kind: double_integrator
  randomize:
    damping: {uniform: [-1.0, 0.5]}
policy: {structure: mpc}
objective: {horizon: 10}
