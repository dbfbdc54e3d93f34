# di_mpc.yaml with a tighter input bound and a different loss weight
extends: di_mpc.yaml
name: di_mpc_tight
policy:
  input_bounds: {lo: [-0.5], hi: [0.5]}
objective:
  loss: {R: 0.1}
