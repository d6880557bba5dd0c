<!--
  Planar two-link arm of paper 4 Sec. VI-A (Spong, Hutchinson & Vidyasagar, Robot Modeling and
  Control, Sec. 7.3): unit link lengths, unit masses concentrated at the link tips, gravity
  g = 10 m/s^2 along +x, so that q = 0 (arm hanging along +x) is the stable equilibrium.
  Each mass is a solid ball of radius 0.05 m (I = 2/5 m r^2 = 1e-3 kg m^2 about its centre):
  MuJoCo needs a positive inertia, and the closed-form oracle uses the same I.
  The links themselves are massless (visual capsules with zero density).
  No joint damping, armature, friction or limits: the torch model has none either.
-->
<mujoco model="rehyb_two_link_arm">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.001" gravity="10 0 0" integrator="Euler">
    <flag contact="disable" constraint="disable"/>
  </option>
  <default>
    <joint damping="0" armature="0" frictionloss="0" limited="false"/>
    <geom contype="0" conaffinity="0" density="0"/>
  </default>
  <worldbody>
    <body name="link1" pos="0 0 0">
      <joint name="shoulder" type="hinge" axis="0 0 1" pos="0 0 0"/>
      <inertial pos="1 0 0" mass="1" diaginertia="0.001 0.001 0.001"/>
      <geom name="link1_geom" type="capsule" fromto="0 0 0 1 0 0" size="0.02"/>
      <geom name="mass1_geom" type="sphere" pos="1 0 0" size="0.05"/>
      <body name="link2" pos="1 0 0">
        <joint name="elbow" type="hinge" axis="0 0 1" pos="0 0 0"/>
        <inertial pos="1 0 0" mass="1" diaginertia="0.001 0.001 0.001"/>
        <geom name="link2_geom" type="capsule" fromto="0 0 0 1 0 0" size="0.02"/>
        <geom name="mass2_geom" type="sphere" pos="1 0 0" size="0.05"/>
        <site name="tip" pos="1 0 0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder_motor" joint="shoulder" gear="1" ctrllimited="true" ctrlrange="-100 100"/>
    <motor name="elbow_motor" joint="elbow" gear="1" ctrllimited="true" ctrlrange="-100 100"/>
  </actuator>
</mujoco>
