<!--
  UR5e-class six-axis articulated arm with an eye-in-hand camera on its flange.

  Kinematics: Universal Robots' published UR5e DH parameters [m]
    d1 = 0.1625, a2 = -0.425, a3 = -0.3922, d4 = 0.1333, d5 = 0.0997, d6 = 0.0996,
  laid out like MuJoCo Menagerie's universal_robots_ur5e (same joint names, same zero
  configuration and axes); d4 is the sum of the shoulder, elbow and wrist offsets
  0.138 - 0.131 + 0.1263.  Masses and inertias: UR's published link masses with
  cylinder-like inertias (only the dynamics of the velocity servo depend on them).

  Joint limits (a cell-restricted UR5e, as a safety configuration would set them, so that
  joint-limit avoidance matters; the real arm allows +-2pi, elbow +-pi) [rad]:
    shoulder_pan  [-pi, 0]        home -pi/2
    shoulder_lift [-pi, 0]        home -pi/2
    elbow         [0.3, 2.8]      home  pi/2   (stays away from the stretched singularity)
    wrist_1       [-pi, 0]        home -pi/2
    wrist_2       [-pi, 0]        home -pi/2
    wrist_3       [-pi, pi]       home  0
  Velocity limits pi rad/s (UR5e data sheet); acceleration 4 rad/s^2 (base joints) and
  6 rad/s^2 (wrist), jerk 40 / 60 rad/s^3: a moderate servoing profile.

  Drives: one MuJoCo velocity actuator per joint, torque = kv (qdot_cmd - qdot) saturated
  at the UR5e joint torques (150 N m size-3 joints, 28 N m wrist joints); gravity is
  compensated by the drives (gravcomp="1" on every moving body), as UR's controller does,
  so the servo has no steady-state gravity error.  Implicit integration keeps the stiff
  velocity loop stable at dt = 2 ms; tracking time constant (I + armature) / kv ~ 5 ms.

  Camera: site camera_optical (OpenCV optical frame: z forward out of the flange, x right,
  y down) 0.06 m in front of the flange; MuJoCo camera eye_in_hand at the same place,
  rotated 180 deg about x (MuJoCo cameras look along -z, y up), fovy 50 deg.

  Conventions shared with afma6.xml: see sim/models/README.md.
-->
<mujoco model="ur5e">
  <compiler angle="radian" autolimits="true"/>
  <option integrator="implicitfast" timestep="0.002"/>

  <custom>
    <numeric name="vservo/velocity_limit" data="3.14159 3.14159 3.14159 3.14159 3.14159 3.14159"/>
    <numeric name="vservo/acceleration_limit" data="4 4 4 6 6 6"/>
    <numeric name="vservo/jerk_limit" data="40 40 40 60 60 60"/>
    <numeric name="vservo/q_home" data="-1.5708 -1.5708 1.5708 -1.5708 -1.5708 0"/>
  </custom>

  <worldbody>
    <body name="base" pos="0 0 0" quat="0 0 0 -1">
      <inertial pos="0 0 0.04" mass="4.0" diaginertia="0.0044 0.0044 0.0072"/>
      <geom name="base_geom" type="cylinder" size="0.06 0.045" pos="0 0 0.045" rgba="0.7 0.7 0.7 1" contype="0" conaffinity="0"/>
      <body name="shoulder_link" pos="0 0 0.1625" gravcomp="1">
        <inertial pos="0 0 0" mass="3.761" diaginertia="0.0103 0.0103 0.0067"/>
        <joint name="shoulder_pan_joint" type="hinge" axis="0 0 1" range="-3.14159 0" damping="0.05" armature="0.5"/>
        <geom name="shoulder_geom" type="cylinder" size="0.06 0.07" rgba="0.2 0.4 0.8 1" contype="0" conaffinity="0"/>
        <body name="upper_arm_link" pos="0 0.138 0" quat="0.7071068 0 0.7071068 0" gravcomp="1">
          <inertial pos="0 0 0.2125" mass="8.058" diaginertia="0.1337 0.1337 0.0151"/>
          <joint name="shoulder_lift_joint" type="hinge" axis="0 1 0" range="-3.14159 0" damping="0.05" armature="0.5"/>
          <geom name="upper_arm_geom" type="capsule" size="0.055" fromto="0 0 0 0 0 0.425" rgba="0.7 0.7 0.7 1" contype="0" conaffinity="0"/>
          <body name="forearm_link" pos="0 -0.131 0.425" gravcomp="1">
            <inertial pos="0 0 0.196" mass="2.846" diaginertia="0.0312 0.0312 0.004"/>
            <joint name="elbow_joint" type="hinge" axis="0 1 0" range="0.3 2.8" damping="0.05" armature="0.5"/>
            <geom name="forearm_geom" type="capsule" size="0.04" fromto="0 0 0 0 0 0.3922" rgba="0.7 0.7 0.7 1" contype="0" conaffinity="0"/>
            <body name="wrist_1_link" pos="0 0 0.3922" quat="0.7071068 0 0.7071068 0" gravcomp="1">
              <inertial pos="0 0.127 0" mass="1.37" diaginertia="0.0025 0.0025 0.0021"/>
              <joint name="wrist_1_joint" type="hinge" axis="0 1 0" range="-3.14159 0" damping="0.01" armature="0.1"/>
              <geom name="wrist_1_geom" type="cylinder" size="0.04 0.05" quat="0.7071068 0.7071068 0 0" pos="0 0.08 0" rgba="0.2 0.4 0.8 1" contype="0" conaffinity="0"/>
              <body name="wrist_2_link" pos="0 0.1263 0" gravcomp="1">
                <inertial pos="0 0 0.1" mass="1.3" diaginertia="0.0025 0.0025 0.0021"/>
                <joint name="wrist_2_joint" type="hinge" axis="0 0 1" range="-3.14159 0" damping="0.01" armature="0.1"/>
                <geom name="wrist_2_geom" type="cylinder" size="0.04 0.05" pos="0 0 0.05" rgba="0.7 0.7 0.7 1" contype="0" conaffinity="0"/>
                <body name="wrist_3_link" pos="0 0 0.0997" gravcomp="1">
                  <inertial pos="0 0.07 0" mass="0.365" diaginertia="0.0003 0.0003 0.0003"/>
                  <joint name="wrist_3_joint" type="hinge" axis="0 1 0" range="-3.14159 3.14159" damping="0.01" armature="0.1"/>
                  <geom name="wrist_3_geom" type="cylinder" size="0.038 0.025" quat="0.7071068 0.7071068 0 0" pos="0 0.075 0" rgba="0.2 0.4 0.8 1" contype="0" conaffinity="0"/>
                  <body name="camera_link" pos="0 0.0996 0" quat="0.7071068 -0.7071068 0 0" gravcomp="1">
                    <inertial pos="0 0 0.03" mass="0.2" diaginertia="0.0002 0.0002 0.0002"/>
                    <geom name="camera_housing" type="box" size="0.03 0.025 0.025" pos="0 0 0.03" rgba="0.1 0.1 0.1 1" contype="0" conaffinity="0"/>
                    <site name="flange" pos="0 0 0" size="0.005" group="5"/>
                    <site name="camera_optical" pos="0 0 0.06" size="0.005" group="5"/>
                    <camera name="eye_in_hand" mode="fixed" pos="0 0 0.06" quat="0 1 0 0" fovy="50"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <velocity name="shoulder_pan_joint" joint="shoulder_pan_joint" kv="600" ctrlrange="-3.14159 3.14159" forcerange="-150 150"/>
    <velocity name="shoulder_lift_joint" joint="shoulder_lift_joint" kv="600" ctrlrange="-3.14159 3.14159" forcerange="-150 150"/>
    <velocity name="elbow_joint" joint="elbow_joint" kv="400" ctrlrange="-3.14159 3.14159" forcerange="-150 150"/>
    <velocity name="wrist_1_joint" joint="wrist_1_joint" kv="40" ctrlrange="-3.14159 3.14159" forcerange="-28 28"/>
    <velocity name="wrist_2_joint" joint="wrist_2_joint" kv="40" ctrlrange="-3.14159 3.14159" forcerange="-28 28"/>
    <velocity name="wrist_3_joint" joint="wrist_3_joint" kv="30" ctrlrange="-3.14159 3.14159" forcerange="-28 28"/>
  </actuator>
</mujoco>
