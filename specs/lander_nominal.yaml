# The paper's §IV-A: the NOMINAL controller, trained with the slosh parameters fixed at their
# nominal values. It is lander_dr.yaml (scenario, mass model, loss, budget: see its comments)
# with plant.randomize emptied: the two controllers share everything but the training distribution.
extends: lander_dr.yaml
name: lander_nominal
description: Lunar lander with fuel slosh, rigid-body MPC, nominal slosh model (no DR)
plant:
  randomize: !replace {}        # nominal: slosh parameters fixed
