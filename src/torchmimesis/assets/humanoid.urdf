<?xml version="1.0"?>
<!-- torchmimesis bundled humanoid: 20 revolute joints in the column order of the mdb .beh files
     (cols 1-10 right side, 11-20 left side; each: hip yaw, roll, pitch(flexion, negative = thigh forward),
     knee (positive = flexed), ankle pitch, roll, shoulder pitch (zero = arms horizontal FORWARD,
     axis +y, positive = arm down: +pi/2 hangs), shoulder swing (axis +z of the forward arm: abduction when
     hanging, negative = right arm out, positive = left arm out), shoulder twist (axis +x = along the
     upper arm), elbow (axis +y, negative = flexed); reading verified by rendering every motion of the real set), 16 markers as fixed
     child links, a head point. Frame {D} = link "trunk": origin at the waist marker, x forward, y left, z up.
     Lengths in metres (about 1.70 m tall: floor at z = -0.89, top of head at z = +0.81).
     Joint limits = per-column min/max over every frame of the real mdb motion set (6624 frames) -/+ 0.15 rad.
     (10 ashibum files end with an extra row, a copy of the one before with r_shoulder_twist - 2 pi, that
     #num_of_poses does not count; load_beh drops it, and the limits are taken without it.) Axes/signs are a hypothesis checked by rendering. -->
<robot name="torchmimesis_humanoid">
  <link name="trunk"/>
  <!-- static (trunk) markers and the head point -->
  <link name="waist"/>
  <joint name="waist_fixed" type="fixed"><parent link="trunk"/><child link="waist"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>
  <link name="chest"/>
  <joint name="chest_fixed" type="fixed"><parent link="trunk"/><child link="chest"/><origin xyz="0 0 0.35" rpy="0 0 0"/></joint>
  <link name="l_shoulder"/>
  <joint name="l_shoulder_fixed" type="fixed"><parent link="trunk"/><child link="l_shoulder"/><origin xyz="0 0.19 0.48" rpy="0 0 0"/></joint>
  <link name="r_shoulder"/>
  <joint name="r_shoulder_fixed" type="fixed"><parent link="trunk"/><child link="r_shoulder"/><origin xyz="0 -0.19 0.48" rpy="0 0 0"/></joint>
  <link name="l_hip"/>
  <joint name="l_hip_fixed" type="fixed"><parent link="trunk"/><child link="l_hip"/><origin xyz="0 0.09 0" rpy="0 0 0"/></joint>
  <link name="r_hip"/>
  <joint name="r_hip_fixed" type="fixed"><parent link="trunk"/><child link="r_hip"/><origin xyz="0 -0.09 0" rpy="0 0 0"/></joint>
  <link name="head"/>
  <joint name="head_fixed" type="fixed"><parent link="trunk"/><child link="head"/><origin xyz="0 0 0.7" rpy="0 0 0"/></joint>
  <!-- right leg: columns 1-6 -->
  <link name="r_hip_yaw_link"/>
  <joint name="r_hip_yaw" type="revolute"><parent link="trunk"/><child link="r_hip_yaw_link"/><origin xyz="0 -0.09 0" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-1.52" upper="1.04" effort="100" velocity="10"/></joint>
  <link name="r_hip_roll_link"/>
  <joint name="r_hip_roll" type="revolute"><parent link="r_hip_yaw_link"/><child link="r_hip_roll_link"/><origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/><limit lower="-0.80" upper="0.33" effort="100" velocity="10"/></joint>
  <link name="r_hip_pitch_link"/>
  <joint name="r_hip_pitch" type="revolute"><parent link="r_hip_roll_link"/><child link="r_hip_pitch_link"/><origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-2.75" upper="0.80" effort="100" velocity="10"/></joint>
  <link name="r_knee_link"/>
  <joint name="r_knee" type="revolute"><parent link="r_hip_pitch_link"/><child link="r_knee_link"/><origin xyz="0 0 -0.41" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-0.25" upper="2.72" effort="100" velocity="10"/></joint>
  <link name="r_knee"/>
  <joint name="r_knee_fixed" type="fixed"><parent link="r_knee_link"/><child link="r_knee"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>
  <link name="r_ankle_pitch_link"/>
  <joint name="r_ankle_pitch" type="revolute"><parent link="r_knee_link"/><child link="r_ankle_pitch_link"/><origin xyz="0 0 -0.41" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-0.99" upper="1.13" effort="100" velocity="10"/></joint>
  <link name="r_ankle_roll_link"/>
  <joint name="r_ankle_roll" type="revolute"><parent link="r_ankle_pitch_link"/><child link="r_ankle_roll_link"/><origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/><limit lower="-1.41" upper="2.44" effort="100" velocity="10"/></joint>
  <link name="r_ankle"/>
  <joint name="r_ankle_fixed" type="fixed"><parent link="r_ankle_roll_link"/><child link="r_ankle"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>
  <link name="r_toe"/>
  <joint name="r_toe_fixed" type="fixed"><parent link="r_ankle_roll_link"/><child link="r_toe"/><origin xyz="0.15 0 -0.05" rpy="0 0 0"/></joint>
  <!-- right arm: columns 7-10 -->
  <link name="r_shoulder_pitch_link"/>
  <joint name="r_shoulder_pitch" type="revolute"><parent link="trunk"/><child link="r_shoulder_pitch_link"/><origin xyz="0 -0.19 0.48" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-1.99" upper="2.83" effort="100" velocity="10"/></joint>
  <link name="r_shoulder_yaw_link"/>
  <joint name="r_shoulder_yaw" type="revolute"><parent link="r_shoulder_pitch_link"/><child link="r_shoulder_yaw_link"/><origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-1.27" upper="0.22" effort="100" velocity="10"/></joint>
  <link name="r_shoulder_twist_link"/>
  <joint name="r_shoulder_twist" type="revolute"><parent link="r_shoulder_yaw_link"/><child link="r_shoulder_twist_link"/><origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/><limit lower="-1.87" upper="1.82" effort="100" velocity="10"/></joint>
  <link name="r_elbow_link"/>
  <joint name="r_elbow" type="revolute"><parent link="r_shoulder_twist_link"/><child link="r_elbow_link"/><origin xyz="0.3 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-2.57" upper="0.66" effort="100" velocity="10"/></joint>
  <link name="r_elbow"/>
  <joint name="r_elbow_fixed" type="fixed"><parent link="r_elbow_link"/><child link="r_elbow"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>
  <link name="r_wrist"/>
  <joint name="r_wrist_fixed" type="fixed"><parent link="r_elbow_link"/><child link="r_wrist"/><origin xyz="0.25 0 0" rpy="0 0 0"/></joint>
  <!-- left leg: columns 11-16 -->
  <link name="l_hip_yaw_link"/>
  <joint name="l_hip_yaw" type="revolute"><parent link="trunk"/><child link="l_hip_yaw_link"/><origin xyz="0 0.09 0" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-0.83" upper="1.46" effort="100" velocity="10"/></joint>
  <link name="l_hip_roll_link"/>
  <joint name="l_hip_roll" type="revolute"><parent link="l_hip_yaw_link"/><child link="l_hip_roll_link"/><origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/><limit lower="-0.35" upper="0.80" effort="100" velocity="10"/></joint>
  <link name="l_hip_pitch_link"/>
  <joint name="l_hip_pitch" type="revolute"><parent link="l_hip_roll_link"/><child link="l_hip_pitch_link"/><origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-2.68" upper="0.80" effort="100" velocity="10"/></joint>
  <link name="l_knee_link"/>
  <joint name="l_knee" type="revolute"><parent link="l_hip_pitch_link"/><child link="l_knee_link"/><origin xyz="0 0 -0.41" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-0.37" upper="2.69" effort="100" velocity="10"/></joint>
  <link name="l_knee"/>
  <joint name="l_knee_fixed" type="fixed"><parent link="l_knee_link"/><child link="l_knee"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>
  <link name="l_ankle_pitch_link"/>
  <joint name="l_ankle_pitch" type="revolute"><parent link="l_knee_link"/><child link="l_ankle_pitch_link"/><origin xyz="0 0 -0.41" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-0.90" upper="1.07" effort="100" velocity="10"/></joint>
  <link name="l_ankle_roll_link"/>
  <joint name="l_ankle_roll" type="revolute"><parent link="l_ankle_pitch_link"/><child link="l_ankle_roll_link"/><origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/><limit lower="-0.85" upper="0.97" effort="100" velocity="10"/></joint>
  <link name="l_ankle"/>
  <joint name="l_ankle_fixed" type="fixed"><parent link="l_ankle_roll_link"/><child link="l_ankle"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>
  <link name="l_toe"/>
  <joint name="l_toe_fixed" type="fixed"><parent link="l_ankle_roll_link"/><child link="l_toe"/><origin xyz="0.15 0 -0.05" rpy="0 0 0"/></joint>
  <!-- left arm: columns 17-20 -->
  <link name="l_shoulder_pitch_link"/>
  <joint name="l_shoulder_pitch" type="revolute"><parent link="trunk"/><child link="l_shoulder_pitch_link"/><origin xyz="0 0.19 0.48" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-1.99" upper="3.00" effort="100" velocity="10"/></joint>
  <link name="l_shoulder_yaw_link"/>
  <joint name="l_shoulder_yaw" type="revolute"><parent link="l_shoulder_pitch_link"/><child link="l_shoulder_yaw_link"/><origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-0.59" upper="1.54" effort="100" velocity="10"/></joint>
  <link name="l_shoulder_twist_link"/>
  <joint name="l_shoulder_twist" type="revolute"><parent link="l_shoulder_yaw_link"/><child link="l_shoulder_twist_link"/><origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/><limit lower="-1.60" upper="2.20" effort="100" velocity="10"/></joint>
  <link name="l_elbow_link"/>
  <joint name="l_elbow" type="revolute"><parent link="l_shoulder_twist_link"/><child link="l_elbow_link"/><origin xyz="0.3 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-2.88" upper="0.61" effort="100" velocity="10"/></joint>
  <link name="l_elbow"/>
  <joint name="l_elbow_fixed" type="fixed"><parent link="l_elbow_link"/><child link="l_elbow"/><origin xyz="0 0 0" rpy="0 0 0"/></joint>
  <link name="l_wrist"/>
  <joint name="l_wrist_fixed" type="fixed"><parent link="l_elbow_link"/><child link="l_wrist"/><origin xyz="0.25 0 0" rpy="0 0 0"/></joint>
</robot>
