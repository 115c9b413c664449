<!-- conformal_reach: a 4-DoF end effector (x, y, z slides and a yaw hinge, position-servoed)
     that must reach a goal pose past a pillar. The pillar and the goal are mocap bodies that
     the env places at every reset. No gravity: the effector floats, as a Cartesian-controlled
     arm's tool does. -->
<mujoco model="conformal_reach">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" gravity="0 0 0" integrator="implicitfast"/>
  <visual>
    <quality offsamples="0" shadowsize="0"/>
    <global offwidth="96" offheight="96"/>
    <headlight ambient="0.5 0.5 0.5" diffuse="0.5 0.5 0.5"/>
  </visual>
  <default>
    <joint damping="7.0" armature="0.01"/>
    <position kp="60" ctrlrange="-1 1"/>
  </default>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" castshadow="false"/>
    <geom name="floor" type="plane" size="0.5 0.5 0.01" rgba="0.55 0.58 0.6 1" contype="0" conaffinity="0"/>
    <body name="effector" pos="0 0 0">
      <joint name="x" type="slide" axis="1 0 0" range="-0.35 0.35"/>
      <joint name="y" type="slide" axis="0 1 0" range="-0.35 0.35"/>
      <joint name="z" type="slide" axis="0 0 1" range="0.01 0.4"/>
      <joint name="yaw" type="hinge" axis="0 0 1" range="-3.2 3.2" damping="0.3"/>
      <geom name="effector" type="box" size="0.025 0.008 0.008" mass="0.2" rgba="0.15 0.35 0.85 1"/>
      <geom name="effector_tip" type="sphere" size="0.009" pos="0.025 0 0" mass="0.01" rgba="0.95 0.75 0.1 1"/>
      <site name="tip" pos="0 0 0" size="0.004"/>
    </body>
    <body name="obstacle" mocap="true" pos="0 0 0">
      <geom name="obstacle" type="cylinder" size="0.05 0.05" pos="0 0 0.05" rgba="0.8 0.2 0.2 1"/>
    </body>
    <body name="goal" mocap="true" pos="0.2 0 0.05">
      <geom name="goal" type="box" size="0.025 0.008 0.008" rgba="0.2 0.8 0.3 0.45" contype="0" conaffinity="0"/>
    </body>
    <camera name="overview" pos="0 -0.42 0.42" xyaxes="1 0 0 0 0.663 0.748" fovy="55"/>
  </worldbody>
  <actuator>
    <position name="x" joint="x" ctrlrange="-0.35 0.35"/>
    <position name="y" joint="y" ctrlrange="-0.35 0.35"/>
    <position name="z" joint="z" ctrlrange="0.01 0.4"/>
    <position name="yaw" joint="yaw" kp="2" ctrlrange="-3.2 3.2"/>
  </actuator>
</mujoco>
