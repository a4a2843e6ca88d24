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
    <material name="groundplane" texture="groundplane" texuniform="true" texrepeat="5 5" reflectance="0.2"/>
  </asset>

  <worldbody>
    <light name="key" pos="0.5 -0.5 2.5" dir="-0.2 0.2 -1" directional="true"/>
    <geom name="floor" size="0 0 0.05" type="plane" material="groundplane" contype="0" conaffinity="0"/>
    <!-- Looks at the arm and the study's circle (about 0.55 m above the floor, 0.3 m out). -->
    <camera name="overview" mode="targetbody" target="base" pos="1.6 -1.2 1.3"/>
  </worldbody>
</mujoco>
