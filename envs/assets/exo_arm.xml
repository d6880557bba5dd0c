<!--
  Four-DoF upper-limb human-exoskeleton arm of paper 3 Sec. V: shoulder (3 hinges) + elbow (1
  hinge) as one rigid kinematic chain (rigid human-exoskeleton coupling). World frame: x forward,
  y to the left, z up; shoulder centre at the origin; gravity -9.81 m/s^2 along z. At q = 0 the
  arm hangs straight down.
  Joints (axes in the parent frame at q = 0):
    shoulder_flex  about +y   (positive: the hand moves backward ... rotation sign per right-hand rule)
    shoulder_abd   about +x   (abduction / adduction)
    shoulder_rot   about +z   (internal / external rotation about the upper-arm long axis)
    elbow_flex     about +y   (flexion)
  Human segments: anthropometric tables of Dempster via Winter (Biomechanics and Motor Control of
  Human Movement, 4th ed., 2009, Table 4.1) for a 70 kg, 1.75 m person:
    upper arm      m = 0.028 M = 1.96 kg, L = 0.186 H = 0.3255 m, CoM 0.436 L = 0.142 m from the
                   shoulder, I_transverse = m (0.322 L)^2 = 0.0215 kg m^2; I_long = m (0.158 L)^2
                   = 0.0052 kg m^2 (longitudinal radius of gyration from de Leva 1996).
    forearm + hand m = 0.022 M = 1.54 kg, L = 0.146 H = 0.2555 m (elbow to wrist), CoM 0.682 L =
                   0.174 m from the elbow, I_transverse = m (0.468 L)^2 = 0.0220 kg m^2;
                   I_long = m (0.121 L)^2 = 0.0015 kg m^2 (assumption, de Leva forearm ratio).
    hand site 0.06 m beyond the wrist (palm centre).
  Exoskeleton links (documented assumptions for a lightweight upper-limb exoskeleton; the design
  of paper 3's reference [18] is not public in this detail):
    shoulder flexion link   0.50 kg, CoM 0.08 m lateral (+y) of the shoulder, box inertia
    shoulder abduction link 0.50 kg, CoM 0.06 m above the shoulder, box inertia
    upper-arm link          0.80 kg, uniform bar of 0.30 m along the arm (CoM 0.15 m), I = m L^2/12
    forearm link            0.50 kg, uniform bar of 0.24 m along the forearm (CoM 0.12 m)
  The exoskeleton links are rigidly attached (joint-less child bodies) to the human segments.
  No joint damping, armature, friction or limits (the torch model has none); joint safety limits
  are enforced by the environment.
-->
<mujoco model="rehyb_exo_arm4">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.001" gravity="0 0 -9.81" integrator="Euler">
    <flag contact="disable" constraint="disable"/>
  </option>
  <default>
    <joint damping="0" armature="0" frictionloss="0" limited="false"/>
    <geom contype="0" conaffinity="0" density="0"/>
  </default>
  <worldbody>
    <geom name="torso" type="box" pos="-0.05 -0.18 -0.25" size="0.10 0.18 0.25" rgba="0.8 0.8 0.8 0.3"/>
    <body name="exo_flex_link" pos="0 0 0">
      <joint name="shoulder_flex" type="hinge" axis="0 1 0" pos="0 0 0"/>
      <inertial pos="0 0.08 0" mass="0.5" diaginertia="0.0015 0.0004 0.0015"/>
      <geom name="flex_link" type="capsule" fromto="0 0.12 0 0 0.02 0" size="0.02" rgba="0.2 0.3 0.6 1"/>
      <body name="exo_abd_link" pos="0 0 0">
        <joint name="shoulder_abd" type="hinge" axis="1 0 0" pos="0 0 0"/>
        <inertial pos="0 0 0.06" mass="0.5" diaginertia="0.0008 0.0008 0.0003"/>
        <geom name="abd_link" type="capsule" fromto="0 0 0.1 0 0 0.02" size="0.02" rgba="0.2 0.3 0.6 1"/>
        <body name="upper_arm" pos="0 0 0">
          <joint name="shoulder_rot" type="hinge" axis="0 0 1" pos="0 0 0"/>
          <inertial pos="0 0 -0.142" mass="1.96" diaginertia="0.0215 0.0215 0.0052"/>
          <geom name="upper_arm_geom" type="capsule" fromto="0 0 0 0 0 -0.3255" size="0.045" rgba="0.9 0.7 0.6 1"/>
          <body name="exo_upper_arm" pos="0 0 0">
            <inertial pos="0 0 -0.15" mass="0.8" diaginertia="0.006 0.006 0.0002"/>
            <geom name="exo_upper_geom" type="box" pos="0.05 0 -0.15" size="0.01 0.02 0.15" rgba="0.2 0.3 0.6 1"/>
          </body>
          <body name="forearm" pos="0 0 -0.3255">
            <joint name="elbow_flex" type="hinge" axis="0 1 0" pos="0 0 0"/>
            <inertial pos="0 0 -0.174" mass="1.54" diaginertia="0.0220 0.0220 0.0015"/>
            <geom name="forearm_geom" type="capsule" fromto="0 0 0 0 0 -0.2555" size="0.035" rgba="0.9 0.7 0.6 1"/>
            <geom name="hand_geom" type="sphere" pos="0 0 -0.3155" size="0.045" rgba="0.9 0.7 0.6 1"/>
            <site name="hand" pos="0 0 -0.3155"/>
            <body name="exo_forearm" pos="0 0 0">
              <inertial pos="0 0 -0.12" mass="0.5" diaginertia="0.0024 0.0024 0.0001"/>
              <geom name="exo_forearm_geom" type="box" pos="0.045 0 -0.12" size="0.01 0.02 0.12" rgba="0.2 0.3 0.6 1"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder_flex_motor" joint="shoulder_flex" gear="1" ctrllimited="true" ctrlrange="-60 60"/>
    <motor name="shoulder_abd_motor" joint="shoulder_abd" gear="1" ctrllimited="true" ctrlrange="-60 60"/>
    <motor name="shoulder_rot_motor" joint="shoulder_rot" gear="1" ctrllimited="true" ctrlrange="-30 30"/>
    <motor name="elbow_flex_motor" joint="elbow_flex" gear="1" ctrllimited="true" ctrlrange="-30 30"/>
  </actuator>
</mujoco>
