# specs/lander_nominal.yaml written as what it is: lander_dr.yaml without domain randomization.
extends: ../../specs/lander_dr.yaml
name: lander_nominal
description: Lunar lander with fuel slosh, rigid-body MPC, nominal slosh model (no DR)
plant:
  randomize: !replace {}        # nominal: slosh parameters fixed
