<?xml version="1.0"?>
<!--
  UR5 (CB3) + OnRobot RG6-like parallel gripper, primitive shapes only, for gondola-rt.

  Frames (see gondola_rt/cell/kinematics.py):
  * base_link = the UR controller base frame (world of the cell), z up; the robot stands on the
    table top at z = 0.
  * each arm link's frame sits on its joint axis at DH frame (i-1) * Rz(q_i) * Tz(d_i), using the
    UR5 CB3 DH table d1 0.089159, a2 -0.425, a3 -0.39225, d4 0.10915, d5 0.09465, d6 0.0823;
    so wrist_3_link is the UR tool flange (getActualTCPPose with a zero TCP offset) and the
    joint angles ur_rtde reports drive this model directly.
  * tcp: 0.20 m along the flange z axis, the centre of the fingertip pads (the fingertips reach
    0.015 m further). The real driver sets the same TCP offset (cell file robot.tcp_offset).
  * fingers close along the tcp y axis; each prismatic finger joint is the distance of its inner
    pad face from the centre plane, so gripper width = left + right (RG6 stroke 0-0.160 m).

  Every link has exactly one collision element and its visual is the same primitive, so the
  rendered robot is exactly what gondola_rt.cell.robot_shapes turns into the fusion self-filter
  (cylinder -> capsule, box -> box). Masses: UR5 datasheet per link (ur_description), RG6 1.25 kg.
  Inertias are those of the solid primitive about its centre.
-->
<robot name="ur5_rg6">
  <material name="ur_grey"><color rgba="0.78 0.79 0.80 1"/></material>
  <material name="ur_blue"><color rgba="0.36 0.55 0.73 1"/></material>
  <material name="rg_dark"><color rgba="0.22 0.23 0.25 1"/></material>
  <material name="rg_pad"><color rgba="0.10 0.10 0.10 1"/></material>

  <!-- base: mounting plate and J1 housing, table top at z = 0 -->
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.043" rpy="0 0 0"/>
      <mass value="4"/>
      <inertia ixx="0.00809033" ixy="0" ixz="0" iyy="0.00809033" iyz="0" izz="0.01125"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.043" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.086"/></geometry>
      <material name="ur_blue"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.043" rpy="0 0 0"/>
      <geometry><cylinder radius="0.075" length="0.086"/></geometry>
    </collision>
  </link>
  <joint name="shoulder_pan_joint" type="revolute">
    <parent link="base_link"/>
    <child link="shoulder_link"/>
    <origin xyz="0 0 0.089159" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.28318530718" upper="6.28318530718" effort="150" velocity="3.15"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <!-- shoulder: J2 housing along the shoulder-lift axis (-y here) -->
  <link name="shoulder_link">
    <inertial>
      <origin xyz="0 -0.04 0" rpy="1.570796326795 0 0"/>
      <mass value="3.7"/>
      <inertia ixx="0.0144608" ixy="0" ixz="0" iyy="0.0144608" iyz="0" izz="0.00666"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.04 0" rpy="1.570796326795 0 0"/>
      <geometry><cylinder radius="0.06" length="0.19"/></geometry>
      <material name="ur_blue"/>
    </visual>
    <collision>
      <origin xyz="0 -0.04 0" rpy="1.570796326795 0 0"/>
      <geometry><cylinder radius="0.06" length="0.19"/></geometry>
    </collision>
  </link>
  <joint name="shoulder_lift_joint" type="revolute">
    <parent link="shoulder_link"/>
    <child link="upper_arm_link"/>
    <origin xyz="0 0 0" rpy="1.570796326795 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.28318530718" upper="6.28318530718" effort="150" velocity="3.15"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <!-- upper arm: tube from shoulder to elbow, 0.13585 m along the joint axis -->
  <link name="upper_arm_link">
    <inertial>
      <origin xyz="-0.2125 0 0.13585" rpy="0 1.570796326795 0"/>
      <mass value="8.393"/>
      <inertia ixx="0.133886" ixy="0" ixz="0" iyy="0.133886" iyz="0" izz="0.0151074"/>
    </inertial>
    <visual>
      <origin xyz="-0.2125 0 0.13585" rpy="0 1.570796326795 0"/>
      <geometry><cylinder radius="0.06" length="0.425"/></geometry>
      <material name="ur_grey"/>
    </visual>
    <collision>
      <origin xyz="-0.2125 0 0.13585" rpy="0 1.570796326795 0"/>
      <geometry><cylinder radius="0.06" length="0.425"/></geometry>
    </collision>
  </link>
  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm_link"/>
    <child link="forearm_link"/>
    <origin xyz="-0.425 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.28318530718" upper="6.28318530718" effort="150" velocity="3.15"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <!-- forearm: tube from elbow to wrist 1, 0.13585 - 0.1197 m along the joint axis -->
  <link name="forearm_link">
    <inertial>
      <origin xyz="-0.196125 0 0.01615" rpy="0 1.570796326795 0"/>
      <mass value="2.275"/>
      <inertia ixx="0.0305912" ixy="0" ixz="0" iyy="0.0305912" iyz="0" izz="0.00284375"/>
    </inertial>
    <visual>
      <origin xyz="-0.196125 0 0.01615" rpy="0 1.570796326795 0"/>
      <geometry><cylinder radius="0.05" length="0.39225"/></geometry>
      <material name="ur_grey"/>
    </visual>
    <collision>
      <origin xyz="-0.196125 0 0.01615" rpy="0 1.570796326795 0"/>
      <geometry><cylinder radius="0.05" length="0.39225"/></geometry>
    </collision>
  </link>
  <joint name="wrist_1_joint" type="revolute">
    <parent link="forearm_link"/>
    <child link="wrist_1_link"/>
    <origin xyz="-0.39225 0 0.10915" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.28318530718" upper="6.28318530718" effort="28" velocity="3.15"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <!-- wrist 1: housing along the J4 axis -->
  <link name="wrist_1_link">
    <inertial>
      <origin xyz="0 0 -0.035" rpy="0 0 0"/>
      <mass value="1.219"/>
      <inertia ixx="0.00184628" ixy="0" ixz="0" iyy="0.00184628" iyz="0" izz="0.00123424"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.035" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.11"/></geometry>
      <material name="ur_blue"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.035" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.11"/></geometry>
    </collision>
  </link>
  <joint name="wrist_2_joint" type="revolute">
    <parent link="wrist_1_link"/>
    <child link="wrist_2_link"/>
    <origin xyz="0 -0.09465 0" rpy="1.570796326795 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.28318530718" upper="6.28318530718" effort="28" velocity="3.15"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <!-- wrist 2: housing along the J5 axis -->
  <link name="wrist_2_link">
    <inertial>
      <origin xyz="0 0 -0.01" rpy="0 0 0"/>
      <mass value="1.219"/>
      <inertia ixx="0.00143994" ixy="0" ixz="0" iyy="0.00143994" iyz="0" izz="0.00123424"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.09"/></geometry>
      <material name="ur_blue"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.09"/></geometry>
    </collision>
  </link>
  <joint name="wrist_3_joint" type="revolute">
    <parent link="wrist_2_link"/>
    <child link="wrist_3_link"/>
    <origin xyz="0 0.0823 0" rpy="-1.570796326795 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-6.28318530718" upper="6.28318530718" effort="28" velocity="3.15"/>
    <dynamics damping="0" friction="0"/>
  </joint>
  <!-- wrist 3: J6 housing up to the tool flange; this frame is the UR flange -->
  <link name="wrist_3_link">
    <inertial>
      <origin xyz="0 0 -0.04" rpy="0 0 0"/>
      <mass value="0.1879"/>
      <inertia ixx="0.000195338" ixy="0" ixz="0" iyy="0.000195338" iyz="0" izz="0.000190249"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.04" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.08"/></geometry>
      <material name="ur_blue"/>
    </visual>
    <collision>
      <origin xyz="0 0 -0.04" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.08"/></geometry>
    </collision>
  </link>
  <joint name="gripper_mount_joint" type="fixed">
    <parent link="wrist_3_link"/>
    <child link="gripper_base_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
  </joint>
  <!-- RG6 body: quick changer, motor and finger linkage -->
  <link name="gripper_base_link">
    <inertial>
      <origin xyz="0 0 0.0625" rpy="0 0 0"/>
      <mass value="1.05"/>
      <inertia ixx="0.00233188" ixy="0" ixz="0" iyy="0.00173687" iyz="0" izz="0.00133437"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.0625" rpy="0 0 0"/>
      <geometry><box size="0.065 0.105 0.125"/></geometry>
      <material name="rg_dark"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0625" rpy="0 0 0"/>
      <geometry><box size="0.065 0.105 0.125"/></geometry>
    </collision>
  </link>
  <joint name="left_finger_joint" type="prismatic">
    <parent link="gripper_base_link"/>
    <child link="left_finger_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="0.08" effort="120" velocity="0.16"/>
    <dynamics damping="0.5" friction="0"/>
  </joint>
  <!-- left finger: inner pad face at y = joint value, z 0.125..0.215 -->
  <link name="left_finger_link">
    <inertial>
      <origin xyz="0 0.007 0.17" rpy="0 0 0"/>
      <mass value="0.1"/>
      <inertia ixx="6.91333e-05" ixy="0" ixz="0" iyy="7.23e-05" iyz="0" izz="6.43333e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 0.007 0.17" rpy="0 0 0"/>
      <geometry><box size="0.024 0.014 0.09"/></geometry>
      <material name="rg_pad"/>
    </visual>
    <collision>
      <origin xyz="0 0.007 0.17" rpy="0 0 0"/>
      <geometry><box size="0.024 0.014 0.09"/></geometry>
    </collision>
    <contact>
      <lateral_friction value="1.5"/>
      <spinning_friction value="0.01"/>
      <rolling_friction value="0"/>
    </contact>
  </link>
  <joint name="right_finger_joint" type="prismatic">
    <parent link="gripper_base_link"/>
    <child link="right_finger_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0" upper="0.08" effort="120" velocity="0.16"/>
    <dynamics damping="0.5" friction="0"/>
  </joint>
  <!-- right finger: inner pad face at y = -joint value -->
  <link name="right_finger_link">
    <inertial>
      <origin xyz="0 -0.007 0.17" rpy="0 0 0"/>
      <mass value="0.1"/>
      <inertia ixx="6.91333e-05" ixy="0" ixz="0" iyy="7.23e-05" iyz="0" izz="6.43333e-06"/>
    </inertial>
    <visual>
      <origin xyz="0 -0.007 0.17" rpy="0 0 0"/>
      <geometry><box size="0.024 0.014 0.09"/></geometry>
      <material name="rg_pad"/>
    </visual>
    <collision>
      <origin xyz="0 -0.007 0.17" rpy="0 0 0"/>
      <geometry><box size="0.024 0.014 0.09"/></geometry>
    </collision>
    <contact>
      <lateral_friction value="1.5"/>
      <spinning_friction value="0.01"/>
      <rolling_friction value="0"/>
    </contact>
  </link>
  <joint name="tcp_joint" type="fixed">
    <parent link="gripper_base_link"/>
    <child link="tcp"/>
    <origin xyz="0 0 0.2" rpy="0 0 0"/>
  </joint>
  <!-- tool centre point: centre of the fingertip pads, between the fingers (a token mass:
       pybullet gives a link without <inertial> 1 kg) -->
  <link name="tcp">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.001"/>
      <inertia ixx="1e-9" ixy="0" ixz="0" iyy="1e-9" iyz="0" izz="1e-9"/>
    </inertial>
  </link>
</robot>
