<?xml version="1.0"?>
<!-- A two-joint planar arm in the vertical plane, written for hrftc-gen: two aluminium links of
     0.5 m and 0.4 m (2.0 kg and 1.2 kg) turning about the y axis, gravity along -z. -->
<robot name="planar2">
  <link name="base"/>
  <link name="upper">
    <inertial>
      <origin xyz="0.25 0 0" rpy="0 0 0"/>
      <mass value="2.0"/>
      <inertia ixx="0.0009" ixy="0" ixz="0" iyy="0.0421167" iyz="0" izz="0.0421167"/>
    </inertial>
  </link>
  <link name="fore">
    <inertial>
      <origin xyz="0.2 0 0" rpy="0 0 0"/>
      <mass value="1.2"/>
      <inertia ixx="0.000375" ixy="0" ixz="0" iyy="0.0161875" iyz="0" izz="0.0161875"/>
    </inertial>
  </link>
  <joint name="shoulder" type="revolute">
    <parent link="base"/>
    <child link="upper"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.14" upper="3.14" effort="150" velocity="3.15"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="upper"/>
    <child link="fore"/>
    <origin xyz="0.5 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.14" upper="3.14" effort="150" velocity="3.15"/>
    <dynamics damping="0.3" friction="0.0"/>
  </joint>
</robot>
