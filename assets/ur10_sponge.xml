<!--
  UR10 (CB3) pressing a poking tool into a kitchen sponge: the softforce cell.

  Kinematics: Universal Robots' published DH table (standard DH, T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)),
    d = [0.1273, 0, 0, 0.163941, 0.1157, 0.0922] m, a = [0, -0.612, -0.5723, 0, 0, 0] m,
    alpha = [pi/2, 0, 0, pi/2, -pi/2, 0].
  Body i carries joint i about its local z and sits at DH frame i-1, so joint angles are the real
  robot's: a joint vector logged from a UR10 gives the same flange pose here as softforce.ur10.dh_fk.
  The world frame is the robot's base frame (z up).
  Masses 4.0 (base), 7.778, 12.93, 3.87, 1.96, 1.96, 0.202 kg; centres of mass after UR's published
  table (given there in DH frame i, converted here to body frames); inertias of solid cylinders
  of the links' size (plausible, not identified).
  Servos: intvelocity actuators (ctrl = joint velocity in rad/s, the activation integrates it into the
  position set-point; force = kp (act - q) - kv qdot), as the real arm's velocity interface; kp and kv
  are about 90 rad/s (armature included) and 0.9 of critical damping per joint at home:
  about 3.4e4 N/m along the tool, 0.6 mm deflection under 20 N; armature models the gear
  train (reflected rotor inertia). ctrlrange = joint velocity limits, forcerange = joint efforts.
  Gravity: compensated as the real controller does, by body gravcomp="1" counted as actuator force
  (actuatorgravcomp), so the efforts include it.
  Collisions are off (contype/conaffinity 0 everywhere): softforce's contact layer supplies the sponge
  force at the site tool_tip.
-->
<mujoco model="ur10_sponge">
  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>
  <option timestep="0.002" integrator="implicitfast">
    <flag contact="disable" constraint="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" group="1" rgba="0.7 0.7 0.72 1"/>
    <joint axis="0 0 1" actuatorgravcomp="true"/>
    <default class="size4">
      <joint armature="2.0" actuatorfrcrange="-330 330"/>
      <intvelocity ctrlrange="-2.094 2.094" forcerange="-330 330" actrange="-6.2832 6.2832"/>
    </default>
    <default class="size3">
      <joint armature="1.0" actuatorfrcrange="-150 150"/>
      <intvelocity ctrlrange="-3.1416 3.1416" forcerange="-150 150" actrange="-6.2832 6.2832"/>
    </default>
    <default class="size2">
      <joint armature="0.3" actuatorfrcrange="-56 56"/>
      <intvelocity ctrlrange="-3.1416 3.1416" forcerange="-56 56" actrange="-6.2832 6.2832"/>
    </default>
  </default>

  <asset>
    <material name="sponge" rgba="0.95 0.85 0.2 1"/>
    <material name="table" rgba="0.55 0.4 0.3 1"/>
    <material name="tool" rgba="0.2 0.4 0.9 1"/>
    <material name="sensor" rgba="0.15 0.15 0.15 1"/>
  </asset>

  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="2 2 0.05" pos="0 0 -0.9" rgba="0.9 0.9 0.9 1"/>
    <geom name="pedestal" type="cylinder" size="0.09 0.45" pos="0 0 -0.45" rgba="0.3 0.3 0.3 1"/>
    <!-- Table under the tool; its top carries the sponge. Visual only. -->
    <geom name="table" type="box" size="0.3 0.3 0.02" pos="-0.688 -0.163941 0.4661" material="table"/>
    <!-- 100 x 70 x 30 mm kitchen sponge; top at z = 0.5161, the tool tip at the home keyframe. -->
    <geom name="sponge" type="box" size="0.05 0.035 0.015" pos="-0.688 -0.163941 0.5011" material="sponge"/>

    <body name="base_link">
      <inertial pos="0 0 0.019" mass="4.0" diaginertia="0.006106 0.006106 0.01125"/>
      <geom type="cylinder" size="0.075 0.019" pos="0 0 0.019"/>
      <body name="shoulder_link" gravcomp="1">
        <joint name="shoulder_pan" class="size4"/>
        <inertial pos="0.021 -0.027 0.1273" mass="7.778" diaginertia="0.031474 0.031474 0.021876"/>
        <geom type="cylinder" size="0.075 0.089" pos="0 0 0.0893"/>
        <body name="upper_arm_link" gravcomp="1" pos="0 0 0.1273" quat="0.7071067811865476 0.7071067811865476 0 0">
          <joint name="shoulder_lift" class="size4"/>
          <inertial pos="-0.232 0 0.158" mass="12.93" diaginertia="0.036366 0.421754 0.421754"/>
          <geom type="cylinder" size="0.075 0.09" pos="0 0 0.09"/>
          <geom type="capsule" size="0.06" fromto="0 0 0.176 -0.612 0 0.176"/>
          <body name="forearm_link" gravcomp="1" pos="-0.612 0 0">
            <joint name="elbow" class="size3"/>
            <inertial pos="-0.3323 0 0.068" mass="3.87" diaginertia="0.006966 0.109111 0.109111"/>
            <geom type="cylinder" size="0.06 0.08" pos="0 0 0.08"/>
            <geom type="capsule" size="0.045" fromto="0 0 0.05 -0.5723 0 0.05"/>
            <body name="wrist_1_link" gravcomp="1" pos="-0.5723 0 0">
              <joint name="wrist_1" class="size2"/>
              <inertial pos="0 -0.018 0.170941" mass="1.96" diaginertia="0.004116 0.004116 0.003528"/>
              <geom type="cylinder" size="0.046 0.06" pos="0 0 0.11"/>
              <body name="wrist_2_link" gravcomp="1" pos="0 0 0.163941" quat="0.7071067811865476 0.7071067811865476 0 0">
                <joint name="wrist_2" class="size2"/>
                <inertial pos="0 0.018 0.1087" mass="1.96" diaginertia="0.004116 0.004116 0.003528"/>
                <geom type="cylinder" size="0.046 0.06" pos="0 0 0.06"/>
                <body name="wrist_3_link" gravcomp="1" pos="0 0 0.1157" quat="0.7071067811865476 -0.7071067811865476 0 0">
                  <joint name="wrist_3" class="size2"/>
                  <inertial pos="0 0 0.0662" mass="0.202" diaginertia="0.000245 0.000245 0.000205"/>
                  <geom type="cylinder" size="0.045 0.02" pos="0 0 0.0722"/>
                  <!-- DH frame 6. -->
                  <site name="flange" pos="0 0 0.0922" size="0.005"/>
                  <!-- Optoforce 6-axis F/T sensor, 70 mm face, about 0.1 kg. -->
                  <body name="ft_sensor" gravcomp="1" pos="0 0 0.0922">
                    <inertial pos="0 0 0.0155" mass="0.1" diaginertia="3.86e-05 3.86e-05 6.13e-05"/>
                    <geom type="cylinder" size="0.035 0.0155" pos="0 0 0.0155" material="sensor"/>
                    <site name="ft_frame" pos="0 0 0.031" size="0.005"/>
                    <!-- 3D-printed poking tool: 20 mm diameter, 100 mm long. -->
                    <body name="tool" gravcomp="1" pos="0 0 0.031">
                      <inertial pos="0 0 0.05" mass="0.03" diaginertia="2.58e-05 2.58e-05 1.5e-06"/>
                      <geom type="cylinder" size="0.01 0.05" pos="0 0 0.05" material="tool"/>
                      <site name="tool_tip" pos="0 0 0.1" size="0.004"/>
                    </body>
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
    <intvelocity name="shoulder_pan" joint="shoulder_pan" kp="40000" kv="900" class="size4"/>
    <intvelocity name="shoulder_lift" joint="shoulder_lift" kp="70000" kv="1500" class="size4"/>
    <intvelocity name="elbow" joint="elbow" kp="27000" kv="600" class="size3"/>
    <intvelocity name="wrist_1" joint="wrist_1" kp="2800" kv="60" class="size2"/>
    <intvelocity name="wrist_2" joint="wrist_2" kp="2500" kv="55" class="size2"/>
    <intvelocity name="wrist_3" joint="wrist_3" kp="2500" kv="55" class="size2"/>
  </actuator>

  <keyframe>
    <!-- Tool straight down, tip just touching the top of the undeformed sponge (z = 0.5161). -->
    <key name="home" qpos="0 -1.5707963267948966 1.5707963267948966 -1.5707963267948966 -1.5707963267948966 0"
         act="0 -1.5707963267948966 1.5707963267948966 -1.5707963267948966 -1.5707963267948966 0"/>
  </keyframe>
</mujoco>
