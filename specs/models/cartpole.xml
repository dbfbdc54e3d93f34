<!-- A cart-pole in MJCF for the `mujoco` plant (specs/mujoco_cartpole.yaml).
     slider: cart position (m, +x right); hinge: pole angle (rad) from UPRIGHT, positive about +y.
     The pole is a 1 m capsule of 0.2 kg on a 1 kg cart; force on the cart |u| <= 20 N.
     Randomizable through the spec's randomize: section: cart_mass, pole_mass, slider_damping,
     hinge_damping, slider_frictionloss, hinge_frictionloss, cart_friction, pole_friction. -->
<mujoco model="cartpole">
  <compiler angle="radian" inertiafromgeom="true"/>
  <option timestep="0.01" integrator="RK4">
    <flag contact="disable"/>
  </option>
  <worldbody>
    <body name="cart" pos="0 0 0">
      <joint name="slider" type="slide" axis="1 0 0" damping="0.05"/>
      <geom name="cart" type="box" size="0.2 0.1 0.05" mass="1.0"/>
      <body name="pole" pos="0 0 0">
        <joint name="hinge" type="hinge" axis="0 1 0" damping="0.01"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 1.0" size="0.02" mass="0.2"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="force" joint="slider" gear="1" ctrllimited="true" ctrlrange="-20 20"/>
  </actuator>
  <keyframe>
    <key name="upright" qpos="0 0" qvel="0 0" ctrl="0"/>
    <key name="down" qpos="0 3.141592653589793" qvel="0 0" ctrl="0"/>
  </keyframe>
</mujoco>
