<?xml version="1.0"?>
<robot name="unseen4">
  <link name="world"/>
  <link name="a"><inertial><origin xyz="0.01 0.02 0.1" rpy="0.1 0 0.2"/><mass value="3.1"/>
    <inertia ixx="0.03" ixy="0.001" ixz="-0.002" iyy="0.028" iyz="0.0005" izz="0.011"/></inertial></link>
  <link name="b"><inertial><origin xyz="0.2 -0.01 0.02" rpy="0 0.3 0"/><mass value="2.2"/>
    <inertia ixx="0.004" ixy="0" ixz="0.0002" iyy="0.05" iyz="0" izz="0.049"/></inertial></link>
  <link name="c"><inertial><origin xyz="0.15 0 -0.01" rpy="0 0 0"/><mass value="1.3"/>
    <inertia ixx="0.002" ixy="0" ixz="0" iyy="0.02" iyz="0.0001" izz="0.021"/></inertial></link>
  <link name="d"><inertial><origin xyz="0 0 0.05" rpy="0 0 0"/><mass value="0.6"/>
    <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.0004"/></inertial></link>
  <link name="tool"><inertial><origin xyz="0 0 0.02" rpy="0 0 0"/><mass value="0.3"/>
    <inertia ixx="0.0002" ixy="0" ixz="0" iyy="0.0002" iyz="0" izz="0.0001"/></inertial></link>
  <joint name="yaw" type="revolute"><parent link="world"/><child link="a"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="50" velocity="2"/></joint>
  <joint name="pitch1" type="revolute"><parent link="a"/><child link="b"/>
    <origin xyz="0 0.05 0.2" rpy="0.2 0 0"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="50" velocity="2"/></joint>
  <joint name="pitch2" type="continuous"><parent link="b"/><child link="c"/>
    <origin xyz="0.4 0 0" rpy="0 0 0.1"/><axis xyz="0 0.6 0.8"/></joint>
  <joint name="slide" type="prismatic"><parent link="c"/><child link="d"/>
    <origin xyz="0.3 0 0" rpy="0 0 0"/><axis xyz="0.8 0 0.6"/><limit lower="0" upper="0.2" effort="50" velocity="1"/></joint>
  <joint name="tool_mount" type="fixed"><parent link="d"/><child link="tool"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/></joint>
</robot>
