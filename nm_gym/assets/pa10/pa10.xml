<!--
  Mitsubishi PA-10 (7-DOF), manufacturer kinematics (link-length set B; sources in
  README.md beside this file and in docs/model.md).

  Body frames follow the standard DH table (all a_i = 0):
    alpha = [-90, +90, -90, +90, -90, +90, 0] deg,  d = [0.315, 0, 0.45, 0, 0.50, 0, 0.08] m,
  so body `linkI` carries joint I about its local z axis and sits in its parent at
  Tz(d_{I-1}) Rx(alpha_{I-1}). Zero pose: arm straight up. The `tip` site is DH frame 7
  (the flange centre).

  S3 is locked at 0 by the equality `S3_lock`, which makes the arm the study's 6R
  (S1 S2 E1 E2 W1 W2). nm_gym.model.load_model(lock_s3=False) deactivates it and gives
  the 7-DOF arm.

  Inertial data: masses and COM offsets from the manufacturer / NUS data set; inertia
  tensors derived (solid cylinders about the COM); every number is sourced in README.md.
  Visual geoms carry no mass and no collision.

  Drives: one torque motor per joint, saturated at the PA-10's joint torque limits
  (siconos HuMAnS modele.sci, tormax). Motor inertia and viscous friction are options of
  nm_gym.model.load_model (off in the file, as in the study's inverse dynamics);
  nm_gym.model.set_velocity_servo turns the motors into velocity servos.
-->
<mujoco model="pa10">
  <compiler angle="degree" autolimits="true"/>

  <option timestep="0.001" integrator="implicitfast"/>

  <default>
    <default class="pa10">
      <joint type="hinge" axis="0 0 1" damping="0" armature="0"/>
      <geom type="capsule" contype="0" conaffinity="0" group="2" mass="0" rgba="0.93 0.93 0.93 1"/>
      <default class="accent">
        <geom type="cylinder" rgba="0.15 0.35 0.75 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="base" childclass="pa10">
      <!-- base 3.04 kg: fixed to the world, carries no dynamics. -->
      <geom name="base_visual" class="accent" size="0.10 0.03" pos="0 0 0.03"/>
      <body name="link1">
        <inertial pos="0 0 0.1575" mass="9.78" diaginertia="0.100673 0.100673 0.039609"/>
        <joint name="S1" range="-177 177"/>
        <geom name="link1_visual" size="0.09" fromto="0 0 0.06 0 0 0.255"/>
        <body name="link2" pos="0 0 0.315" quat="1 -1 0 0">
          <inertial pos="0 -0.06325 0" mass="8.41" diaginertia="0.0414893 0.026912 0.0414893"/>
          <joint name="S2" range="-91 91"/>
          <geom name="S2_housing" class="accent" size="0.085 0.09" pos="0 0 0"/>
          <body name="link3" quat="1 1 0 0">
            <inertial pos="0 0 0.36056" mass="3.51" diaginertia="0.022581 0.022581 0.0085995"/>
            <joint name="S3" range="-174 174"/>
            <geom name="link3_visual" size="0.07" fromto="0 0 0.09 0 0 0.38"/>
            <body name="link4" pos="0 0 0.45" quat="1 -1 0 0">
              <inertial pos="0 -0.04609 0" mass="4.31" diaginertia="0.013361 0.0105595 0.013361"/>
              <joint name="E1" range="-137 137"/>
              <geom name="E1_housing" class="accent" size="0.07 0.08" pos="0 0 0"/>
              <body name="link5" quat="1 1 0 0">
                <inertial pos="0 0 0.3353" mass="3.45" diaginertia="0.02898 0.02898 0.00621"/>
                <joint name="E2" range="-255 255"/>
                <geom name="link5_visual" size="0.06" fromto="0 0 0.08 0 0 0.44"/>
                <body name="link6" pos="0 0 0.5" quat="1 -1 0 0">
                  <inertial pos="0 0.03 0" mass="1.46" diaginertia="0.00212917 0.001825 0.00212917"/>
                  <joint name="W1" range="-165 165"/>
                  <geom name="W1_housing" class="accent" size="0.05 0.06" pos="0 0 0"/>
                  <body name="link7" quat="1 1 0 0">
                    <inertial pos="0 0 0.051" mass="0.24" diaginertia="0.000128 0.000128 0.000192"/>
                    <joint name="W2" range="-255 255"/>
                    <geom name="flange_visual" class="accent" size="0.04 0.01" pos="0 0 0.07"/>
                    <site name="tip" pos="0 0 0.08" size="0.01" rgba="1 0.3 0.1 1"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <equality>
    <!-- No joint2: S3 is held at polycoef[0] = 0 rad. -->
    <joint name="S3_lock" joint1="S3" polycoef="0 0 0 0 0"/>
  </equality>

  <actuator>
    <!-- Joint torque drives (N m): ctrl is the torque command, saturated at the drive's limit. -->
    <motor name="S1" joint="S1" ctrlrange="-158 158" forcerange="-158 158"/>
    <motor name="S2" joint="S2" ctrlrange="-158 158" forcerange="-158 158"/>
    <motor name="S3" joint="S3" ctrlrange="-68 68" forcerange="-68 68"/>
    <motor name="E1" joint="E1" ctrlrange="-68 68" forcerange="-68 68"/>
    <motor name="E2" joint="E2" ctrlrange="-17 17" forcerange="-17 17"/>
    <motor name="W1" joint="W1" ctrlrange="-17 17" forcerange="-17 17"/>
    <motor name="W2" joint="W2" ctrlrange="-17 17" forcerange="-17 17"/>
  </actuator>

  <sensor>
    <!-- What the physics modes measure: the tip (flange centre) in the world frame, the
         joint rates and the torques the drives apply (after saturation). -->
    <framepos name="tip_pos" objtype="site" objname="tip"/>
    <jointvel name="S1_vel" joint="S1"/>
    <jointvel name="S2_vel" joint="S2"/>
    <jointvel name="S3_vel" joint="S3"/>
    <jointvel name="E1_vel" joint="E1"/>
    <jointvel name="E2_vel" joint="E2"/>
    <jointvel name="W1_vel" joint="W1"/>
    <jointvel name="W2_vel" joint="W2"/>
    <actuatorfrc name="S1_torque" actuator="S1"/>
    <actuatorfrc name="S2_torque" actuator="S2"/>
    <actuatorfrc name="S3_torque" actuator="S3"/>
    <actuatorfrc name="E1_torque" actuator="E1"/>
    <actuatorfrc name="E2_torque" actuator="E2"/>
    <actuatorfrc name="W1_torque" actuator="W1"/>
    <actuatorfrc name="W2_torque" actuator="W2"/>
  </sensor>

  <keyframe>
    <!-- The study's initial pose [15, -37, 0, 80, 15, -45, -15] deg, in radians. -->
    <key name="home" qpos="0.2617993877991494 -0.6457718232379019 0 1.3962634015954636 0.2617993877991494 -0.7853981633974483 -0.2617993877991494"/>
  </keyframe>
</mujoco>
