<mujoco model="pa10 scene">
  <include file="pa10.xml"/>

  <statistic center="0.3 0.1 0.5" extent="1.0"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="150" elevation="-25" offwidth="640" offheight="480"/>
  </visual>

  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.3 0.5 0.7" rgb2="0 0 0" width="512" height="3072"/>
    <texture type="2d" name="groundplane" builtin="checker" mark="edge" rgb1="0.2 0.3 0.4" rgb2="0.1 0.2 0.3"
      markrgb="0.8 0.8 0.8" width="300" height="300"/>
    <material name="groundplane" texture="groundplane" texuniform="true" texrepeat="5 5" reflectance="0"/>
  </asset>

  <worldbody>
    <light name="key" pos="0.5 -0.5 2.5" dir="-0.2 0.2 -1" directional="true"/>
    <geom name="floor" size="0 0 0.05" type="plane" material="groundplane" contype="0" conaffinity="0"/>
    <!-- A massless marker between the base and the study's circle (tip height 1.12 m,
         circle centre 0.27 m out); the camera looks at it from the front right, above. -->
    <body name="view_target" pos="0.18 0.05 0.8"/>
    <camera name="overview" mode="targetbody" target="view_target" pos="1.25 -1.0 1.45"/>
  </worldbody>
</mujoco>
