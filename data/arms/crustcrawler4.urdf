<?xml version="1.0"?>
<!--
  crustcrawler4: a four-joint arm after the CrustCrawler manipulator of the ICANN 2016 paper
  ("a light-weight, low budget manipulator with 9 Robotis Dynamixel servomotors, which we used in a
  four articulated DoF setup").

  Where the numbers come from: the CrustCrawler AX-18A Smart Robotic Arm, built from Robotis
  Dynamixel AX-18A servos (300 degrees of travel, i.e. +-150 degrees about the centre; 1.8 N m stall
  torque; about 97 rpm = 10.2 rad/s without load; 54.5 g each). The shoulder and the elbow are driven
  by servo pairs, which is how the nine-servo arm ends up with four articulated joints here: base yaw,
  shoulder pitch, elbow pitch and wrist pitch (wrist roll and the gripper are left out).

  The link lengths (base 0.11 m to the shoulder axis, upper arm 0.17 m, forearm 0.17 m, wrist to tool
  point 0.12 m) and the pitch limits are APPROXIMATIONS of the arm's published dimensions and of the
  travel its brackets leave the servos: they are not measured from a CAD model or a real arm. The
  masses and inertias are rough estimates (servos plus brackets as boxes); they matter only because
  PyBullet wants an inertial for every link, not for the kinematics.

  Zero configuration: the arm stands straight up along +z; the pitch joints turn about +y.
-->
<robot name="crustcrawler4">
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <mass value="0.35"/>
      <inertia ixx="4.0e-4" ixy="0" ixz="0" iyy="4.0e-4" iyz="0" izz="6.0e-4"/>
    </inertial>
  </link>

  <!-- base yaw servo: +-150 deg, the full AX-18A travel -->
  <joint name="base_yaw" type="revolute">
    <parent link="base_link"/>
    <child link="turret_link"/>
    <origin xyz="0 0 0.045" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.618" upper="2.618" effort="1.8" velocity="10.2"/>
  </joint>

  <link name="turret_link">
    <inertial>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <mass value="0.12"/>
      <inertia ixx="6.0e-5" ixy="0" ixz="0" iyy="6.0e-5" iyz="0" izz="4.0e-5"/>
    </inertial>
  </link>

  <!-- shoulder pitch (servo pair): about +-105 deg before the upper arm hits the base -->
  <joint name="shoulder_pitch" type="revolute">
    <parent link="turret_link"/>
    <child link="upper_arm_link"/>
    <origin xyz="0 0 0.065" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.833" upper="1.833" effort="3.6" velocity="10.2"/>
  </joint>

  <link name="upper_arm_link">
    <inertial>
      <origin xyz="0 0 0.085" rpy="0 0 0"/>
      <mass value="0.16"/>
      <inertia ixx="4.2e-4" ixy="0" ixz="0" iyy="4.2e-4" iyz="0" izz="3.0e-5"/>
    </inertial>
  </link>

  <!-- elbow pitch (servo pair): about +-120 deg -->
  <joint name="elbow_pitch" type="revolute">
    <parent link="upper_arm_link"/>
    <child link="forearm_link"/>
    <origin xyz="0 0 0.17" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.094" upper="2.094" effort="3.6" velocity="10.2"/>
  </joint>

  <link name="forearm_link">
    <inertial>
      <origin xyz="0 0 0.085" rpy="0 0 0"/>
      <mass value="0.14"/>
      <inertia ixx="3.6e-4" ixy="0" ixz="0" iyy="3.6e-4" iyz="0" izz="2.5e-5"/>
    </inertial>
  </link>

  <!-- wrist pitch: about +-100 deg -->
  <joint name="wrist_pitch" type="revolute">
    <parent link="forearm_link"/>
    <child link="wrist_link"/>
    <origin xyz="0 0 0.17" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.745" upper="1.745" effort="1.8" velocity="10.2"/>
  </joint>

  <link name="wrist_link">
    <inertial>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <mass value="0.10"/>
      <inertia ixx="1.0e-4" ixy="0" ixz="0" iyy="1.0e-4" iyz="0" izz="2.0e-5"/>
    </inertial>
  </link>

  <!-- the tool point between the gripper fingers -->
  <joint name="tool_joint" type="fixed">
    <parent link="wrist_link"/>
    <child link="tool_link"/>
    <origin xyz="0 0 0.12" rpy="0 0 0"/>
  </joint>

  <link name="tool_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.01"/>
      <inertia ixx="1.0e-7" ixy="0" ixz="0" iyy="1.0e-7" iyz="0" izz="1.0e-7"/>
    </inertial>
  </link>
</robot>
