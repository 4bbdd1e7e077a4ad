<!--
  Afma6 gantry scene: the robot (afma6.xml, base frame 1.6 m above the floor, z down), a
  light, a floor, and the visual-servoing target: a dark plate (0.40 m x 0.30 m x 0.01 m)
  with four white dots (radius 0.012 m) at the corners of a 0.20 m x 0.14 m rectangle
  (vision.target.TargetModel), held by a fixture that is not modelled.
  Target frame (site "target", on the plate's face): z along the plate normal pointing away
  from the camera side, dots target_dot0..3 at (-0.10,-0.07), (+0.10,-0.07), (+0.10,+0.07),
  (-0.10,+0.07) [m].

  The target is placed from the desired view of the reproduction (sim/reproduce.py,
  docs in the README "Reproducing the paper"): at the home keyframe (= the desired joint
  configuration q*), the target is centred on the optical axis at 0.55 m and tilted 20 deg
  about its long-side (x) axis, i.e. target pose in the camera frame
  cMt = (Rx(-20 deg), (0, 0, 0.55)).  Tilting about the long side keeps the stacked
  interaction matrix well conditioned (METHOD.md section 5).
-->
<mujoco model="afma6_scene">
  <include file="afma6.xml"/>

  <statistic center="0 -0.3 1.0" extent="1.6"/>
  <visual>
    <headlight diffuse="0.5 0.5 0.5" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="60" elevation="-25" offwidth="1280" offheight="960"/>
  </visual>

  <asset>
    <material name="floor_mat" rgba="0.30 0.30 0.32 1" specular="0" shininess="0"/>
    <material name="plate_mat" rgba="0.05 0.05 0.05 1" specular="0" shininess="0"/>
    <material name="dot_mat" rgba="1 1 1 1" emission="1" specular="0"/>
  </asset>

  <worldbody>
    <light name="top" pos="0 0 3" dir="0 0 -1" directional="true" diffuse="0.6 0.6 0.6" specular="0 0 0" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.05" material="floor_mat" contype="0" conaffinity="0"/>
    <body name="target" pos="-0.1008584 0.05481296 1.074943" quat="0.04839084 -0.6932378 -0.7188704 -0.01746646">
      <site name="target" pos="0 0 0" size="0.005" group="5"/>
      <geom name="target_plate" type="box" size="0.2 0.15 0.005" pos="0 0 0.005" material="plate_mat" contype="0" conaffinity="0"/>
      <geom name="target_dot0" type="cylinder" size="0.012 0.0001" pos="-0.10 -0.07 -0.0001" material="dot_mat" contype="0" conaffinity="0"/>
      <geom name="target_dot1" type="cylinder" size="0.012 0.0001" pos="0.10 -0.07 -0.0001" material="dot_mat" contype="0" conaffinity="0"/>
      <geom name="target_dot2" type="cylinder" size="0.012 0.0001" pos="0.10 0.07 -0.0001" material="dot_mat" contype="0" conaffinity="0"/>
      <geom name="target_dot3" type="cylinder" size="0.012 0.0001" pos="-0.10 0.07 -0.0001" material="dot_mat" contype="0" conaffinity="0"/>
      <site name="target_dot0" pos="-0.10 -0.07 0" size="0.002" group="5"/>
      <site name="target_dot1" pos="0.10 -0.07 0" size="0.002" group="5"/>
      <site name="target_dot2" pos="0.10 0.07 0" size="0.002" group="5"/>
      <site name="target_dot3" pos="-0.10 0.07 0" size="0.002" group="5"/>
    </body>
  </worldbody>

  <keyframe>
    <key name="home" qpos="-0.2433079 0.06571331 0.003064608 1.24873 1.891301 -1.26851"/>
  </keyframe>
</mujoco>
