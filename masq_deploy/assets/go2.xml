<!--
  Unitree Go2 for masq-deploy, built from the published figures (masses, inertias, joint placements,
  ranges and motor limits) of the Go2 description. Body frames follow the Go2 URDF: each body's origin
  sits on its joint axis, hip at the trunk's hip mount, thigh 0.0955 m outward of the hip, calf 0.213 m
  below the thigh origin.

  Units: m, kg, kg m^2, rad, N m, s.

  Simulation choices, measured in benchmarks/sim_rtf.py and tests/drivers/mujoco_sim:
  - 500 Hz physics (timestep 0.002 s), the rate of the robot's low-level loop.
  - implicitfast integration, because the joint damping and the PD law are stiff at this step.
  - elliptic friction cones and impratio 100: feet stick instead of creeping under a static stance.
  - Only the floor and the robot collide; the robot's own geoms never collide with each other
    (contype 0, conaffinity 1 on the robot, contype 1, conaffinity 0 on the floor).

  Actuators are plain torque motors (gear 1, ctrlrange = the motor torque limit). The PD law of the
  Go2's motor drivers is computed by masq_deploy.drivers.mujoco_sim, not by MuJoCo.
-->
<mujoco model="go2">
  <compiler angle="radian" autolimits="true"/>

  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="100"/>

  <default>
    <default class="go2">
      <joint type="hinge" armature="0.01" damping="0.1" frictionloss="0.2"/>
      <geom contype="0" conaffinity="1" condim="3" friction="0.6 0.005 0.0001"/>
      <default class="hip">
        <joint axis="1 0 0" range="-1.0472 1.0472"/>
        <motor ctrlrange="-23.7 23.7"/>
      </default>
      <default class="front_thigh">
        <joint axis="0 1 0" range="-1.5708 3.4907"/>
        <motor ctrlrange="-23.7 23.7"/>
      </default>
      <default class="rear_thigh">
        <joint axis="0 1 0" range="-0.5236 4.5379"/>
        <motor ctrlrange="-23.7 23.7"/>
      </default>
      <default class="calf">
        <joint axis="0 1 0" range="-2.7227 -0.83776"/>
        <motor ctrlrange="-45.43 45.43"/>
      </default>
      <default class="limb">
        <geom type="capsule" rgba="0.25 0.25 0.27 1"/>
      </default>
      <!-- priority 1: the foot's friction and condim win over the floor's when the two are combined. -->
      <default class="foot">
        <geom type="sphere" size="0.022" pos="-0.002 0 -0.213" priority="1" condim="6"
              friction="0.8 0.02 0.001" rgba="0.1 0.1 0.1 1"/>
      </default>
      <default class="visual">
        <geom contype="0" conaffinity="0" group="2" rgba="0.8 0.8 0.82 1"/>
      </default>
    </default>
  </default>

  <asset>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256" rgb1="0.2 0.3 0.4"
             rgb2="0.1 0.2 0.3" mark="edge" markrgb="0.8 0.8 0.8"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid" contype="1" conaffinity="0" condim="3"
          friction="1 0.005 0.0001"/>

    <body name="base" pos="0 0 0.33" childclass="go2">
      <freejoint name="base"/>
      <!-- Trunk inertia on the body axes: smallest about x (the long axis), largest about z. -->
      <inertial pos="0.021112 0 -0.005366" mass="6.921" diaginertia="0.0244531 0.0980771 0.107027"/>
      <geom name="trunk" type="box" size="0.19 0.045 0.055" rgba="0.8 0.8 0.82 1"/>
      <geom class="visual" name="head" type="box" size="0.03 0.04 0.04" pos="0.22 0 0.01"/>
      <site name="imu" pos="-0.02557 0 0.04232"/>

      <body name="FL_hip" pos="0.1934 0.0465 0">
        <!-- Hip inertia on the body axes: the thigh motor inside spins about y, hence the largest Iyy. -->
        <inertial pos="-0.0054 0.0019 -0.0001" mass="0.678" diaginertia="0.000479967 0.00088403 0.000596003"/>
        <joint name="FL_hip_joint" class="hip"/>
        <geom class="visual" type="cylinder" size="0.046 0.02" pos="0 0.055 0" zaxis="0 1 0"/>
        <body name="FL_thigh" pos="0 0.0955 0">
          <inertial pos="-0.0037 -0.0223 -0.0327" mass="1.152" diaginertia="0.00594973 0.00584149 0.000878787"/>
          <joint name="FL_thigh_joint" class="front_thigh"/>
          <geom class="limb" name="FL_thigh_geom" size="0.022" fromto="0 0 -0.02 0 0 -0.19"/>
          <body name="FL_calf" pos="0 0 -0.213">
            <inertial pos="0.0063 0 -0.1414" mass="0.241352" diaginertia="0.0014901 0.00146356 5.31397e-05"/>
            <joint name="FL_calf_joint" class="calf"/>
            <geom class="limb" name="FL_calf_geom" size="0.012" fromto="0 0 -0.02 -0.0015 0 -0.185"/>
            <geom class="foot" name="FL_foot"/>
          </body>
        </body>
      </body>

      <body name="FR_hip" pos="0.1934 -0.0465 0">
        <inertial pos="-0.0054 -0.0019 -0.0001" mass="0.678" diaginertia="0.000479967 0.00088403 0.000596003"/>
        <joint name="FR_hip_joint" class="hip"/>
        <geom class="visual" type="cylinder" size="0.046 0.02" pos="0 -0.055 0" zaxis="0 1 0"/>
        <body name="FR_thigh" pos="0 -0.0955 0">
          <inertial pos="-0.0037 0.0223 -0.0327" mass="1.152" diaginertia="0.00594973 0.00584149 0.000878787"/>
          <joint name="FR_thigh_joint" class="front_thigh"/>
          <geom class="limb" name="FR_thigh_geom" size="0.022" fromto="0 0 -0.02 0 0 -0.19"/>
          <body name="FR_calf" pos="0 0 -0.213">
            <inertial pos="0.0063 0 -0.1414" mass="0.241352" diaginertia="0.0014901 0.00146356 5.31397e-05"/>
            <joint name="FR_calf_joint" class="calf"/>
            <geom class="limb" name="FR_calf_geom" size="0.012" fromto="0 0 -0.02 -0.0015 0 -0.185"/>
            <geom class="foot" name="FR_foot"/>
          </body>
        </body>
      </body>

      <body name="RL_hip" pos="-0.1934 0.0465 0">
        <inertial pos="0.0054 0.0019 -0.0001" mass="0.678" diaginertia="0.000479967 0.00088403 0.000596003"/>
        <joint name="RL_hip_joint" class="hip"/>
        <geom class="visual" type="cylinder" size="0.046 0.02" pos="0 0.055 0" zaxis="0 1 0"/>
        <body name="RL_thigh" pos="0 0.0955 0">
          <inertial pos="-0.0037 -0.0223 -0.0327" mass="1.152" diaginertia="0.00594973 0.00584149 0.000878787"/>
          <joint name="RL_thigh_joint" class="rear_thigh"/>
          <geom class="limb" name="RL_thigh_geom" size="0.022" fromto="0 0 -0.02 0 0 -0.19"/>
          <body name="RL_calf" pos="0 0 -0.213">
            <inertial pos="0.0063 0 -0.1414" mass="0.241352" diaginertia="0.0014901 0.00146356 5.31397e-05"/>
            <joint name="RL_calf_joint" class="calf"/>
            <geom class="limb" name="RL_calf_geom" size="0.012" fromto="0 0 -0.02 -0.0015 0 -0.185"/>
            <geom class="foot" name="RL_foot"/>
          </body>
        </body>
      </body>

      <body name="RR_hip" pos="-0.1934 -0.0465 0">
        <inertial pos="0.0054 -0.0019 -0.0001" mass="0.678" diaginertia="0.000479967 0.00088403 0.000596003"/>
        <joint name="RR_hip_joint" class="hip"/>
        <geom class="visual" type="cylinder" size="0.046 0.02" pos="0 -0.055 0" zaxis="0 1 0"/>
        <body name="RR_thigh" pos="0 -0.0955 0">
          <inertial pos="-0.0037 0.0223 -0.0327" mass="1.152" diaginertia="0.00594973 0.00584149 0.000878787"/>
          <joint name="RR_thigh_joint" class="rear_thigh"/>
          <geom class="limb" name="RR_thigh_geom" size="0.022" fromto="0 0 -0.02 0 0 -0.19"/>
          <body name="RR_calf" pos="0 0 -0.213">
            <inertial pos="0.0063 0 -0.1414" mass="0.241352" diaginertia="0.0014901 0.00146356 5.31397e-05"/>
            <joint name="RR_calf_joint" class="calf"/>
            <geom class="limb" name="RR_calf_geom" size="0.012" fromto="0 0 -0.02 -0.0015 0 -0.185"/>
            <geom class="foot" name="RR_foot"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- Declared in SDK order (FR, FL, RR, RL), so ctrl[i] is motor i on the wire. -->
  <actuator>
    <motor name="FR_hip_joint" joint="FR_hip_joint" class="hip"/>
    <motor name="FR_thigh_joint" joint="FR_thigh_joint" class="front_thigh"/>
    <motor name="FR_calf_joint" joint="FR_calf_joint" class="calf"/>
    <motor name="FL_hip_joint" joint="FL_hip_joint" class="hip"/>
    <motor name="FL_thigh_joint" joint="FL_thigh_joint" class="front_thigh"/>
    <motor name="FL_calf_joint" joint="FL_calf_joint" class="calf"/>
    <motor name="RR_hip_joint" joint="RR_hip_joint" class="hip"/>
    <motor name="RR_thigh_joint" joint="RR_thigh_joint" class="rear_thigh"/>
    <motor name="RR_calf_joint" joint="RR_calf_joint" class="calf"/>
    <motor name="RL_hip_joint" joint="RL_hip_joint" class="hip"/>
    <motor name="RL_thigh_joint" joint="RL_thigh_joint" class="rear_thigh"/>
    <motor name="RL_calf_joint" joint="RL_calf_joint" class="calf"/>
  </actuator>

  <sensor>
    <framequat name="imu_quat" objtype="site" objname="imu"/>
    <gyro name="imu_gyro" site="imu"/>
    <accelerometer name="imu_acc" site="imu"/>
  </sensor>
</mujoco>
