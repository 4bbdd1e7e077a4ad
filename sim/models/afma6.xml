<!--
  Afma6: the paper's six-axis gantry robot (three prismatic joints x, y, z, then three
  revolute joints), with an eye-in-hand camera.  Kinematics exactly those published in the
  paper / ViSP's vpAfma6 (shared/METHOD.md section 6), in the gantry's BASE frame:

      p(q) = (q1 + L cos q4,  q2 + L sin q4,  q3),   L = -0.06924 m
      R(q) = Rz(q4) · Rx(q5) · M0 · Rz(q6),
      M0   = [[0,1,0],[0,0,1],[1,0,0]]   (quat (0.5,-0.5,-0.5,-0.5))

  which, multiplied out, is the published matrix with rows
  [s4 s5 c6 + c4 s6, -s4 s5 s6 + c4 c6, -s4 c5], [-c4 s5 c6 + s4 s6, c4 s5 s6 + s4 c6, c4 c5],
  [c5 c6, -c5 s6, s5].  Chain: slide x -> slide y -> slide z (body at (q1, q2, q3)) ->
  hinge q4 about the base z axis -> offset L along the rotated x axis -> hinge q5 about that
  x axis -> constant rotation M0 -> hinge q6 about the effector z axis.

  Simplification: the real robot couples q6 to q5 (q6 moves by 0.009091 q5); this model
  omits the coupling, so q6 is an independent joint.

  Camera: the optical frame (site camera_optical, OpenCV convention: z forward along the
  optical axis, x right, y down) COINCIDES with the published effector frame (identity
  eMc): the published rotation is the camera orientation and the published position is the
  optical centre.  The optical axis is the axis of joint 6.

  The base frame has its z axis pointing DOWN (as the gantry's vertical axis): the base
  body is rotated 180 deg about the world x axis and hangs at 1.6 m.  q3 > 0 lowers the
  camera.  q5 = 0 looks horizontally along base +y (world -y), q5 = pi/2 straight down
  (a wrist singularity: q4 and q6 then turn about the same axis).

  Joint limits (m, m, m, rad, rad, rad) are the published ones.  Velocity, acceleration
  and jerk limits are this model's (order of magnitude of the real robot's drives).
  Follows /work/notes/model-conventions.md (loads in MuJoCo and pinocchio.buildModelFromMJCF).
-->
<mujoco model="afma6">
  <compiler angle="radian" autolimits="true"/>
  <option integrator="implicitfast" timestep="0.002"/>

  <custom>
    <numeric name="vservo/velocity_limit" data="0.5 0.5 0.5 1.5 1.5 1.5"/>
    <numeric name="vservo/acceleration_limit" data="2.0 2.0 2.0 6.0 6.0 6.0"/>
    <numeric name="vservo/jerk_limit" data="20.0 20.0 20.0 60.0 60.0 60.0"/>
    <numeric name="vservo/q_home" data="0.0 0.0 0.0 0.0 0.9 0.0"/>
  </custom>

  <default>
    <default class="afma6">
      <geom contype="0" conaffinity="0" group="2"/>
      <joint damping="0.01" armature="0.01"/>
      <default class="afma6_frame">
        <geom type="box" rgba="0.55 0.57 0.6 1"/>
      </default>
      <default class="afma6_carriage">
        <geom type="box" rgba="0.9 0.55 0.1 1"/>
      </default>
      <default class="afma6_wrist">
        <geom type="cylinder" rgba="0.25 0.35 0.6 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <!-- Fixed gantry base: its frame is the frame of the published kinematics (z down). -->
    <body name="afma6_base" childclass="afma6" pos="0 0 1.6" quat="0 1 0 0">
      <!-- Frame: two rails along x, at y = +-0.85, carried by four posts (base -z is up). -->
      <geom class="afma6_frame" name="rail_left" pos="0 -0.85 -0.15" size="1.0 0.04 0.04"/>
      <geom class="afma6_frame" name="rail_right" pos="0 0.85 -0.15" size="1.0 0.04 0.04"/>
      <geom class="afma6_frame" name="post0" pos="-1.0 -0.85 0.65" size="0.04 0.04 0.84"/>
      <geom class="afma6_frame" name="post1" pos="1.0 -0.85 0.65" size="0.04 0.04 0.84"/>
      <geom class="afma6_frame" name="post2" pos="-1.0 0.85 0.65" size="0.04 0.04 0.84"/>
      <geom class="afma6_frame" name="post3" pos="1.0 0.85 0.65" size="0.04 0.04 0.84"/>

      <body name="afma6_x" gravcomp="1">
        <joint name="joint1" type="slide" axis="1 0 0" range="-0.7501 0.6001" damping="1"/>
        <inertial pos="0 0 -0.15" mass="8" diaginertia="2 0.1 2"/>
        <geom class="afma6_carriage" name="bridge" pos="0 0 -0.15" size="0.06 0.85 0.05"/>

        <body name="afma6_y" gravcomp="1">
          <joint name="joint2" type="slide" axis="0 1 0" range="-0.6501 0.6701" damping="1"/>
          <inertial pos="0 0 -0.15" mass="6" diaginertia="0.1 0.1 0.1"/>
          <geom class="afma6_carriage" name="saddle" pos="0 0 -0.15" size="0.1 0.1 0.07"/>

          <body name="afma6_z" gravcomp="1">
            <joint name="joint3" type="slide" axis="0 0 1" range="-0.5001 0.4601" damping="1"/>
            <inertial pos="0 0 -0.3" mass="4" diaginertia="0.15 0.15 0.01"/>
            <geom class="afma6_frame" name="column" pos="0 0 -0.45" size="0.04 0.04 0.4"/>

            <body name="afma6_wrist4" gravcomp="1">
              <joint name="joint4" type="hinge" axis="0 0 1" range="-2.7301 2.7301"/>
              <inertial pos="-0.035 0 0" mass="1.0" diaginertia="0.004 0.004 0.004"/>
              <geom class="afma6_wrist" name="wrist4" pos="0 0 -0.03" size="0.045 0.03"/>
              <geom class="afma6_wrist" name="wrist4_arm" type="box" pos="-0.035 0 0" size="0.035 0.03 0.03"/>

              <!-- Offset L = -0.06924 m along the rotated x axis: the axes of joints 5 and 6
                   meet at the effector point. -->
              <body name="afma6_wrist5" pos="-0.06924 0 0" gravcomp="1">
                <joint name="joint5" type="hinge" axis="1 0 0" range="-0.3001 2.4801"/>
                <inertial pos="0 0 0" mass="0.6" diaginertia="0.002 0.002 0.002"/>
                <geom class="afma6_wrist" name="wrist5" quat="0.7071068 0 0.7071068 0" size="0.035 0.04"/>

                <body name="afma6_camera" quat="0.5 -0.5 -0.5 -0.5" gravcomp="1">
                  <joint name="joint6" type="hinge" axis="0 0 1" range="-1.5901 1.5901"/>
                  <inertial pos="0 0 -0.03" mass="0.3" diaginertia="0.0008 0.0008 0.0005"/>
                  <geom name="camera_housing" type="box" pos="0 0 -0.035" size="0.03 0.025 0.035"
                        rgba="0.1 0.1 0.12 1"/>
                  <geom name="camera_lens" type="cylinder" pos="0 0 -0.005" size="0.015 0.005"
                        rgba="0.05 0.05 0.05 1"/>
                  <site name="camera_optical" pos="0 0 0" size="0.006" rgba="1 0 0 1" group="5"/>
                  <camera name="eye_in_hand" mode="fixed" pos="0 0 0" quat="0 1 0 0" fovy="60"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <velocity name="joint1" joint="joint1" kv="2000" ctrlrange="-0.5 0.5" forcerange="-3000 3000"/>
    <velocity name="joint2" joint="joint2" kv="1200" ctrlrange="-0.5 0.5" forcerange="-2000 2000"/>
    <velocity name="joint3" joint="joint3" kv="600" ctrlrange="-0.5 0.5" forcerange="-1000 1000"/>
    <velocity name="joint4" joint="joint4" kv="2.5" ctrlrange="-1.5 1.5" forcerange="-20 20"/>
    <velocity name="joint5" joint="joint5" kv="1.5" ctrlrange="-1.5 1.5" forcerange="-10 10"/>
    <velocity name="joint6" joint="joint6" kv="1.0" ctrlrange="-1.5 1.5" forcerange="-5 5"/>
  </actuator>
</mujoco>
