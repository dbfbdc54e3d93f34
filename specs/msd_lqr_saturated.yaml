# The LQR baseline of msd_mpc_bounded, held to the same |u| <= 2 N (u = clip(−K x)).
extends: msd_mpc_bounded.yaml
name: msd_lqr_saturated
description: Mass-spring-damper, |u| <= 2 N, LQR gain of the loss's weights, saturated at the actuator limit
policy: {structure: linear_gain, K: lqr, input_bounds: {from_plant: true}}
