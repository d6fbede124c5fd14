<?xml version="1.0"?>
<!--
  First three joints of an Omni-type haptic arm (3D Systems Touch / Phantom
  Omni) for palpate's rigid-body model and simulator.

  Geometry from the device's published dimensions: waist and shoulder axes
  0.09 m above the base plate, shoulder to elbow 0.134 m, elbow to the tip of
  the third link 0.1325 m.  Joint conventions follow docs/conventions.md:
  q1 about +z, q2 from the horizontal (axis -y: positive raises the arm),
  q3 relative to the upper arm (axis -y).

  Masses and inertias are palpate's own estimates of the device's links as
  slender aluminium tubes with their drive hardware lumped in, chosen to be
  physically consistent and of the magnitude of the paper's Table A1
  (inertial terms 1e-4 to 1e-3 kg m^2, gravity terms of a few 1e-3 kg m).
  Viscous damping is Table A1's pi4..pi6 (N m s/rad).  Visual geometry is
  primitive shapes (no meshes).
-->
<robot name="omni3">
  <link name="base_link">
    <visual>
      <origin xyz="0 0 0.01" rpy="0 0 0"/>
      <geometry><cylinder radius="0.07" length="0.02"/></geometry>
    </visual>
  </link>

  <joint name="waist" type="revolute">
    <parent link="base_link"/>
    <child link="turret"/>
    <origin xyz="0 0 0.09" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1.0" upper="1.0" effort="0.9" velocity="10"/>
    <dynamics damping="0.01706838" friction="0"/>
  </joint>
  <link name="turret">
    <inertial>
      <origin xyz="0 0 -0.03" rpy="0 0 0"/>
      <mass value="0.12"/>
      <inertia ixx="1.2e-4" ixy="0" ixz="0" iyy="1.2e-4" iyz="0" izz="1.5e-4"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.04" rpy="0 0 0"/>
      <geometry><cylinder radius="0.03" length="0.08"/></geometry>
    </visual>
  </link>

  <joint name="shoulder" type="revolute">
    <parent link="turret"/>
    <child link="upper_arm"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-0.35" upper="1.6" effort="0.9" velocity="10"/>
    <dynamics damping="0.01920879" friction="0"/>
  </joint>
  <link name="upper_arm">
    <inertial>
      <origin xyz="0.06 0 0" rpy="0 0 0"/>
      <mass value="0.045"/>
      <inertia ixx="3.0e-6" ixy="0" ixz="0" iyy="7.0e-5" iyz="0" izz="7.0e-5"/>
    </inertial>
    <visual>
      <origin xyz="0.067 0 0" rpy="0 1.5707963 0"/>
      <geometry><cylinder radius="0.006" length="0.134"/></geometry>
    </visual>
  </link>

  <joint name="elbow" type="revolute">
    <parent link="upper_arm"/>
    <child link="lower_arm"/>
    <origin xyz="0.134 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-2.6" upper="-0.35" effort="0.44" velocity="10"/>
    <dynamics damping="0.01622868" friction="0"/>
  </joint>
  <link name="lower_arm">
    <inertial>
      <origin xyz="0.075 0 0" rpy="0 0 0"/>
      <mass value="0.035"/>
      <inertia ixx="2.0e-6" ixy="0" ixz="0" iyy="5.5e-5" iyz="0" izz="5.5e-5"/>
    </inertial>
    <visual>
      <origin xyz="0.066 0 0" rpy="0 1.5707963 0"/>
      <geometry><cylinder radius="0.005" length="0.1325"/></geometry>
    </visual>
  </link>

  <joint name="tip_joint" type="fixed">
    <parent link="lower_arm"/>
    <child link="tip"/>
    <origin xyz="0.1325 0 0" rpy="0 0 0"/>
  </joint>
  <link name="tip">
    <visual>
      <geometry><sphere radius="0.004"/></geometry>
    </visual>
  </link>
</robot>
