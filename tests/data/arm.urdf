<?xml version="1.0"?>
<!-- A small second tree for Humanoid.from_urdf tests: a planar 2-link arm (joints about z) with a
     tip marker, and a branch carrying a prismatic slider and a continuous wheel with rpy offsets.
     Joint document order (shoulder, elbow, slider, wheel) differs from a depth-first order. -->
<robot name="test_arm">
  <link name="base"/>
  <link name="base_mark"/>
  <link name="upper"/>
  <link name="fore"/>
  <link name="tip"/>
  <link name="carriage"/>
  <link name="wheel"/>
  <link name="rim"/>
  <joint name="base_mark_fixed" type="fixed">
    <parent link="base"/><child link="base_mark"/><origin xyz="0.05 0 0"/>
  </joint>
  <joint name="shoulder" type="revolute">
    <parent link="base"/><child link="upper"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="1" velocity="1"/>
  </joint>
  <joint name="slider" type="prismatic">
    <parent link="base"/><child link="carriage"/>
    <origin xyz="0 0.2 0" rpy="0.2 -0.1 0.3"/><axis xyz="1 0 0"/>
    <limit lower="-0.5" upper="0.5" effort="1" velocity="1"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="upper"/><child link="fore"/>
    <origin xyz="0.3 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" effort="1" velocity="1"/>
  </joint>
  <joint name="tip_fixed" type="fixed">
    <parent link="fore"/><child link="tip"/><origin xyz="0.2 0 0"/>
  </joint>
  <joint name="wheel_spin" type="continuous">
    <parent link="carriage"/><child link="wheel"/>
    <origin xyz="0.1 0 0.05" rpy="1.0 0.4 -0.7"/><axis xyz="0 0.6 0.8"/>
  </joint>
  <joint name="rim_fixed" type="fixed">
    <parent link="wheel"/><child link="rim"/><origin xyz="0.07 0.02 -0.03" rpy="0.5 0 0.2"/>
  </joint>
</robot>
