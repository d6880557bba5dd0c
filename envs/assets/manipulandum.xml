<!--
  Two-DoF planar manipulandum of paper 1 Sec. V-A: two orthogonally mounted linear rail stages
  (Copley Controls Thrustube modules) driven by linear servo motors, a cart with a handle on the
  upper rail, workspace +-0.20 m in both axes, horizontal plane (gravity along -z is orthogonal
  to both rails and does no work).
  Moving masses (documented estimates, not from a data sheet of the exact device):
    x stage: forcer + carriage of the lower rail + the complete upper rail stage  6.0 kg
    y stage: forcer + cart + handle + 6-axis force-torque sensor (JR3 75M25)      2.0 kg
  so H = diag(8.0, 2.0) kg, C = 0, g = 0.
  Joint ranges are +-0.25 m (mechanical end stops beyond the +-0.20 m safety limit, which the
  environment enforces by terminating the run). No joint damping, armature or friction (the torch
  model has none); actuator force limit +-150 N per axis.
-->
<mujoco model="rehyb_manipulandum">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.00025" gravity="0 0 -9.81" integrator="Euler">
    <flag contact="disable" constraint="disable"/>
  </option>
  <default>
    <joint damping="0" armature="0" frictionloss="0" limited="false"/>
    <geom contype="0" conaffinity="0" density="0"/>
  </default>
  <worldbody>
    <geom name="frame_x" type="box" pos="0 0 -0.06" size="0.25 0.02 0.01" rgba="0.5 0.5 0.5 1"/>
    <body name="x_stage" pos="0 0 0">
      <joint name="x" type="slide" axis="1 0 0" pos="0 0 0"/>
      <inertial pos="0 0 -0.03" mass="6.0" diaginertia="0.08 0.02 0.08"/>
      <geom name="y_rail" type="box" pos="0 0 -0.03" size="0.02 0.25 0.01" rgba="0.6 0.6 0.6 1"/>
      <body name="y_stage" pos="0 0 0">
        <joint name="y" type="slide" axis="0 1 0" pos="0 0 0"/>
        <inertial pos="0 0 0.02" mass="2.0" diaginertia="0.002 0.002 0.002"/>
        <geom name="cart" type="box" pos="0 0 0" size="0.03 0.03 0.01" rgba="0.2 0.4 0.8 1"/>
        <geom name="handle" type="cylinder" pos="0 0 0.05" size="0.015 0.04" rgba="0.3 0.3 0.3 1"/>
        <site name="handle" pos="0 0 0.05"/>
        <!-- The participant's arm, rigidly coupled at the handle (no joint). Mass 0 here; the
             environment sets it to the participant's effective endpoint mass, so the arm's inertia
             is part of the unknown human term f_i, not of the known device model H. -->
        <body name="human_arm" pos="0 0 0.08">
          <inertial pos="0 0 0" mass="0" diaginertia="0 0 0"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="x_motor" joint="x" gear="1" ctrllimited="true" ctrlrange="-150 150"/>
    <motor name="y_motor" joint="y" gear="1" ctrllimited="true" ctrlrange="-150 150"/>
  </actuator>
</mujoco>
