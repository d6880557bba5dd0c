<!--
  FES-driven elbow (rehyb/FESElbow-v0): one hinge, forearm + hand as one rigid body.

  Anthropometry for a 70 kg, 1.75 m person (Dempster's segment parameters as tabulated by
  D. A. Winter, "Biomechanics and Motor Control of Human Movement", 4th ed., Table 4.1):
    forearm + hand mass 0.022 x 70 kg = 1.54 kg, elbow-to-wrist length 0.2555 m,
    CoM 0.682 L = 0.174 m from the elbow, moment of inertia about the CoM 0.0220 kg m^2.
  The upper arm hangs vertically and is fixed (the elbow is the only DoF); q = 0 is the forearm
  hanging straight down (full extension), q > 0 is flexion, so gravity acts as the extensor.
  The muscle torque of envs/fes_muscle.py is applied as a generalised force (qfrc_applied);
  passive tissue elasticity and damping live in that muscle model, not here.
  Anatomical range 0 .. 145 deg (2.53 rad) as a soft joint limit.
-->
<mujoco model="fes_elbow">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" gravity="0 0 -9.81" integrator="implicitfast"/>
  <worldbody>
    <body name="upper_arm" pos="0 0 0">
      <geom name="upper_arm_geom" type="capsule" fromto="0 0 0 0 0 0.3255" size="0.04" mass="0" contype="0" conaffinity="0"/>
      <body name="forearm" pos="0 0 0">
        <joint name="elbow" type="hinge" axis="0 -1 0" range="0 2.53" limited="true" damping="0" armature="0"/>
        <inertial pos="0 0 -0.174" mass="1.54" diaginertia="0.0220 0.0220 0.0022"/>
        <geom name="forearm_geom" type="capsule" fromto="0 0 0 0 0 -0.2555" size="0.03" mass="0" contype="0" conaffinity="0"/>
      </body>
    </body>
  </worldbody>
</mujoco>
