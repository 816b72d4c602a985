<?xml version="1.0"?>
<!-- A six-joint arm written for hrftc-gen: the link lengths and masses of Universal Robots'
     UR5 (d1 0.089, a2 0.425, a3 0.392, d4 0.109, d5 0.095, d6 0.082 m; 3.7, 8.39, 2.28,
     1.22, 1.22, 0.19 kg), each link a solid rod of plausible radius, viscous damping at the
     joints. Not the manufacturer's model. -->
<robot name="arm6">
  <link name="base"/>
  <link name="shoulder_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="3.7"/>
      <inertia ixx="0.00577231" ixy="0" ixz="0" iyy="0.00577231" iyz="0" izz="0.00666"/>
    </inertial>
  </link>
  <link name="upper_arm">
    <inertial>
      <origin xyz="0 0 0.2125" rpy="0 0 0"/>
      <mass value="8.393"/>
      <inertia ixx="0.131578" ixy="0" ixz="0" iyy="0.131578" iyz="0" izz="0.0104913"/>
    </inertial>
  </link>
  <link name="forearm">
    <inertial>
      <origin xyz="0 0 0.196" rpy="0 0 0"/>
      <mass value="2.275"/>
      <inertia ixx="0.0300421" ixy="0" ixz="0" iyy="0.0300421" iyz="0" izz="0.00182"/>
    </inertial>
  </link>
  <link name="wrist_1">
    <inertial>
      <origin xyz="0 0.05 0" rpy="0 0 0"/>
      <mass value="1.219"/>
      <inertia ixx="0.00169451" ixy="0" ixz="0" iyy="0.0009752" iyz="0" izz="0.00169451"/>
    </inertial>
  </link>
  <link name="wrist_2">
    <inertial>
      <origin xyz="0 0 0.047" rpy="0 0 0"/>
      <mass value="1.219"/>
      <inertia ixx="0.00140439" ixy="0" ixz="0" iyy="0.00140439" iyz="0" izz="0.0009752"/>
    </inertial>
  </link>
  <link name="wrist_3">
    <inertial>
      <origin xyz="0 0.041 0" rpy="0 0 0"/>
      <mass value="0.1879"/>
      <inertia ixx="0.000162831" ixy="0" ixz="0" iyy="0.000115089" iyz="0" izz="0.000162831"/>
    </inertial>
  </link>
  <joint name="shoulder_pan" type="revolute">
    <parent link="base"/>
    <child link="shoulder_link"/>
    <origin xyz="0 0 0.089159" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14" upper="3.14" effort="150" velocity="3.15"/>
    <dynamics damping="2.0" friction="0.0"/>
  </joint>
  <joint name="shoulder_lift" type="revolute">
    <parent link="shoulder_link"/>
    <child link="upper_arm"/>
    <origin xyz="0 0.13585 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.14" upper="3.14" effort="150" velocity="3.15"/>
    <dynamics damping="2.0" friction="0.0"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="upper_arm"/>
    <child link="forearm"/>
    <origin xyz="0 -0.1197 0.425" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.14" upper="3.14" effort="150" velocity="3.15"/>
    <dynamics damping="1.0" friction="0.0"/>
  </joint>
  <joint name="wrist_1" type="revolute">
    <parent link="forearm"/>
    <child link="wrist_1"/>
    <origin xyz="0 0 0.39225" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.14" upper="3.14" effort="150" velocity="3.15"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>
  <joint name="wrist_2" type="revolute">
    <parent link="wrist_1"/>
    <child link="wrist_2"/>
    <origin xyz="0 0.093 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.14" upper="3.14" effort="150" velocity="3.15"/>
    <dynamics damping="0.5" friction="0.0"/>
  </joint>
  <joint name="wrist_3" type="revolute">
    <parent link="wrist_2"/>
    <child link="wrist_3"/>
    <origin xyz="0 0 0.09465" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-3.14" upper="3.14" effort="150" velocity="3.15"/>
    <dynamics damping="0.2" friction="0.0"/>
  </joint>
</robot>
