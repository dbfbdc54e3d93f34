name: bad_yaml
plant: {kind: double_integrator
policy: {structure: mpc}
