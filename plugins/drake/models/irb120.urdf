<?xml version="1.0"?>
<!--
  ABB IRB120 (3 kg / 0.58 m), written for mlmd from ABB's published kinematics as the
  ROS-Industrial irb120_3_58 description states them (DESIGN.md section 4):
    joint origins from the previous joint: j2 z 0.29, j3 z 0.27, j4 z 0.07, j5 x 0.302,
    j6 x 0.072; axes z, y, y, x, y, x; limits +-165, +-110, -110..+70, +-160, +-120,
    +-400 deg; max speeds 250, 250, 250, 320, 320, 420 deg/s.
  tool0 is the flange (link_6) rotated +90 deg about y, so at zero joints tool0 is at
  (0.374, 0, 0.630) m with its z axis along base +x.
  Collision geometry is deliberately simple (cylinders and boxes that envelop each
  link); visuals reuse it. Masses and inertias are rough figures for simulation only.
  The tool (suction cup or gripper) is added in code from the cell config.
-->
<robot name="irb120">
  <link name="base_link">
    <inertial><origin xyz="0 0 0.06"/><mass value="6.0"/>
      <inertia ixx="0.03" ixy="0" ixz="0" iyy="0.03" iyz="0" izz="0.03"/></inertial>
    <visual><origin xyz="-0.01 0 0.07"/><geometry><box size="0.20 0.18 0.12"/></geometry>
      <material name="abb_orange"><color rgba="0.93 0.47 0.13 1"/></material></visual>
    <collision><origin xyz="-0.01 0 0.07"/><geometry><box size="0.20 0.18 0.12"/></geometry></collision>
  </link>
  <link name="link_1">
    <inertial><origin xyz="0 0 0.23"/><mass value="3.0"/>
      <inertia ixx="0.015" ixy="0" ixz="0" iyy="0.015" iyz="0" izz="0.01"/></inertial>
    <visual><origin xyz="0 0 0.225"/><geometry><cylinder radius="0.07" length="0.15"/></geometry>
      <material name="abb_orange"/></visual>
    <collision><origin xyz="0 0 0.225"/><geometry><cylinder radius="0.07" length="0.15"/></geometry></collision>
  </link>
  <link name="link_2">
    <inertial><origin xyz="0 0 0.135"/><mass value="3.0"/>
      <inertia ixx="0.02" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.005"/></inertial>
    <visual><origin xyz="0 0 0.135"/><geometry><box size="0.07 0.09 0.26"/></geometry>
      <material name="abb_orange"/></visual>
    <collision><origin xyz="0 0 0.135"/><geometry><box size="0.07 0.09 0.26"/></geometry></collision>
  </link>
  <link name="link_3">
    <inertial><origin xyz="0.02 0 0.05"/><mass value="2.0"/>
      <inertia ixx="0.005" ixy="0" ixz="0" iyy="0.005" iyz="0" izz="0.005"/></inertial>
    <visual><origin xyz="0.02 0 0.05"/><geometry><box size="0.14 0.09 0.10"/></geometry>
      <material name="abb_orange"/></visual>
    <collision><origin xyz="0.02 0 0.05"/><geometry><box size="0.14 0.09 0.10"/></geometry></collision>
  </link>
  <link name="link_4">
    <inertial><origin xyz="0.17 0 0"/><mass value="1.0"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.004" iyz="0" izz="0.004"/></inertial>
    <visual><origin xyz="0.17 0 0" rpy="0 1.5707963267948966 0"/><geometry><cylinder radius="0.038" length="0.19"/></geometry>
      <material name="abb_orange"/></visual>
    <collision><origin xyz="0.17 0 0" rpy="0 1.5707963267948966 0"/><geometry><cylinder radius="0.038" length="0.19"/></geometry></collision>
  </link>
  <link name="link_5">
    <inertial><origin xyz="0 0 0"/><mass value="0.5"/>
      <inertia ixx="0.0005" ixy="0" ixz="0" iyy="0.0005" iyz="0" izz="0.0005"/></inertial>
    <visual><origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/><geometry><cylinder radius="0.035" length="0.075"/></geometry>
      <material name="abb_grey"><color rgba="0.6 0.6 0.6 1"/></material></visual>
    <collision><origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/><geometry><cylinder radius="0.035" length="0.075"/></geometry></collision>
  </link>
  <link name="link_6">
    <inertial><origin xyz="0 0 0"/><mass value="0.1"/>
      <inertia ixx="0.0001" ixy="0" ixz="0" iyy="0.0001" iyz="0" izz="0.0001"/></inertial>
    <visual><origin xyz="-0.006 0 0" rpy="0 1.5707963267948966 0"/><geometry><cylinder radius="0.02" length="0.012"/></geometry>
      <material name="abb_grey"/></visual>
    <collision><origin xyz="-0.006 0 0" rpy="0 1.5707963267948966 0"/><geometry><cylinder radius="0.02" length="0.012"/></geometry></collision>
  </link>
  <link name="tool0"/>

  <joint name="joint_1" type="revolute">
    <parent link="base_link"/><child link="link_1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.8797932657906435" upper="2.8797932657906435" effort="100" velocity="4.363323129985824"/>
  </joint>
  <joint name="joint_2" type="revolute">
    <parent link="link_1"/><child link="link_2"/>
    <origin xyz="0 0 0.29" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.9198621771937625" upper="1.9198621771937625" effort="100" velocity="4.363323129985824"/>
  </joint>
  <joint name="joint_3" type="revolute">
    <parent link="link_2"/><child link="link_3"/>
    <origin xyz="0 0 0.27" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1.9198621771937625" upper="1.2217304763960306" effort="50" velocity="4.363323129985824"/>
  </joint>
  <joint name="joint_4" type="revolute">
    <parent link="link_3"/><child link="link_4"/>
    <origin xyz="0 0 0.07" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-2.792526803190927" upper="2.792526803190927" effort="20" velocity="5.585053606381854"/>
  </joint>
  <joint name="joint_5" type="revolute">
    <parent link="link_4"/><child link="link_5"/>
    <origin xyz="0.302 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.0943951023931953" upper="2.0943951023931953" effort="20" velocity="5.585053606381854"/>
  </joint>
  <joint name="joint_6" type="revolute">
    <parent link="link_5"/><child link="link_6"/>
    <origin xyz="0.072 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-6.981317007977318" upper="6.981317007977318" effort="10" velocity="7.330382858376184"/>
  </joint>
  <joint name="joint_6-tool0" type="fixed">
    <parent link="link_6"/><child link="tool0"/>
    <origin xyz="0 0 0" rpy="0 1.5707963267948966 0"/>
  </joint>
</robot>
