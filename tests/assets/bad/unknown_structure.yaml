name: bad_structure
plant: {kind: double_integrator}
policy: {structure: mcp}
objective: {horizon: 10}
