<!--
  Written by `python -m sim.experiments.scenario_rules` (do not edit): the UR5e cell of
  ur5e_scene.xml with the target placed by the UR5e scenario rule (sim/experiments/scenario_rules.py),
  on a stand, for `vservo reproduce` and `vservo demo`.
-->
<!--
  UR5e scene: the arm on the floor at the world origin, a light, and the visual-servoing
  target on the floor in front of it: a dark plate (0.40 m x 0.30 m x 0.01 m) with four white
  dots (radius 0.012 m) at the corners of a 0.20 m x 0.14 m rectangle (vision.target.TargetModel).
  Target frame (site "target", on the plate's face): z along the plate normal pointing away
  from the camera side (into the plate), dots target_dot0..3 at
  (-0.10,-0.07), (+0.10,-0.07), (+0.10,+0.07), (-0.10,+0.07) [m].
  The plate is 10 deg rotated about the vertical and offset from the camera axis at the
  home keyframe, so that the home view is not a trivial desired view.
  The home keyframe (UR "home": arm folded over the target, flange pointing down) puts the
  camera 0.42 m above the plate with all four dots in the image.
-->
<mujoco model="ur5e_scene">
  <include file="ur5e.xml"/>

  <statistic center="0 0.3 0.3" extent="0.9"/>
  <visual>
    <headlight diffuse="0.5 0.5 0.5" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="120" elevation="-20" offwidth="1280" offheight="960"/>
  </visual>

  <asset>
    <material name="floor_mat" rgba="0.30 0.30 0.32 1" specular="0" shininess="0"/>
    <material name="plate_mat" rgba="0.05 0.05 0.05 1" specular="0" shininess="0"/>
    <material name="dot_mat" rgba="1 1 1 1" emission="1" specular="0"/>
  </asset>

  <worldbody>
    <light name="top" pos="0 0.5 2.5" dir="0 0 -1" directional="true" diffuse="0.6 0.6 0.6" specular="0 0 0" castshadow="false"/>
    <geom name="floor" type="plane" size="3 3 0.05" material="floor_mat"/>
    <body name="target" pos="-0.3739019 0.5857711 0.4212095" quat="0.2108502 -0.6601041 0.5706429 0.4406489">
      <site name="target" pos="0 0 0" size="0.005" group="5"/>
      <geom name="target_plate" type="box" size="0.2 0.15 0.005" pos="0 0 0.005" material="plate_mat"/>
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
    <key name="home" qpos="-1.5708 -1.5708 1.5708 -1.5708 -1.5708 0"/>
  </keyframe>
</mujoco>
