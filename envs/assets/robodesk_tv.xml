<!-- RoboDesk-style TV desk (SPEC §4.5), written for latent-ecl (not RoboDesk's assets).

Frame: x to the right, y away from the camera, z up; the desk top is at z = 0 (metres).
A 5-joint arm (base yaw, shoulder, elbow, wrist pitch, wrist roll) with a two-finger gripper stands
at the back left of the desk and is driven by position actuators (envs/robodesk.py solves the
inverse kinematics of the end-effector target in closed form). The green button is a spring-loaded
slide joint; the TV screen shows the texture "tv_screen", which the env overwrites every frame.
The three scene lights are swung and dimmed by the env (lights 0-2, in this order).
-->
<mujoco model="robodesk_tv">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" gravity="0 0 -9.81"/>

  <visual>
    <global offwidth="192" offheight="192" fovy="40"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.25 0.25 0.25" specular="0 0 0"/>
    <quality shadowsize="1024" offsamples="4"/>
    <map znear="0.05" zfar="20"/>
  </visual>

  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.6 0.68" rgb2="0.2 0.22 0.26"
             width="32" height="32"/>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.32 0.3 0.3" rgb2="0.26 0.25 0.25"
             width="64" height="64"/>
    <texture name="wood" type="2d" builtin="flat" rgb1="0.62 0.46 0.3" width="8" height="8"
             mark="random" markrgb="0.55 0.4 0.25" random="0.3"/>
    <!-- The TV picture: 80 x 60 RGB, overwritten by the env (video frame with the green blend). -->
    <texture name="tv_screen" type="2d" builtin="flat" rgb1="0 0 0" width="80" height="60"/>
    <material name="floor" texture="floor" texrepeat="3 2" reflectance="0.05"/>
    <material name="wall" rgba="0.72 0.74 0.78 1"/>
    <material name="desk" texture="wood" texrepeat="3 2" rgba="1 1 1 1" reflectance="0.1"/>
    <material name="leg" rgba="0.25 0.25 0.27 1"/>
    <material name="arm" rgba="0.92 0.92 0.94 1" specular="0.4" shininess="0.5"/>
    <material name="joint" rgba="0.22 0.22 0.25 1"/>
    <material name="finger" rgba="0.15 0.15 0.17 1"/>
    <material name="tv_frame" rgba="0.08 0.08 0.09 1" specular="0.5"/>
    <!-- Emissive so the picture looks like a screen, not a lit poster. -->
    <material name="tv_screen" texture="tv_screen" emission="0.45" specular="0" rgba="1 1 1 1"/>
    <material name="button_housing" rgba="0.85 0.85 0.82 1"/>
    <material name="green_button" rgba="0.1 0.85 0.2 1" emission="0.15"/>
  </asset>

  <default>
    <geom contype="1" conaffinity="1" friction="1 0.005 0.0001" solref="0.004 1"/>
    <joint damping="2" armature="0.01"/>
    <default class="arm">
      <geom material="arm" type="capsule" mass="0.4"/>
      <joint damping="1" armature="0.05"/>
      <position kp="1000" kv="40" forcelimited="true" forcerange="-150 150"/>
    </default>
    <default class="finger">
      <geom material="finger" type="box" mass="0.05"/>
      <joint type="slide" damping="5" armature="0.01"/>
      <position kp="300" forcelimited="true" forcerange="-20 20"/>
    </default>
    <default class="decor">
      <geom contype="0" conaffinity="0"/>
    </default>
  </default>

  <worldbody>
    <light name="lamp_left" pos="-0.6 -0.3 1.6" dir="0.3 0.2 -1" directional="false" castshadow="true"
           diffuse="0.5 0.5 0.5" specular="0.2 0.2 0.2" cutoff="70" exponent="2"/>
    <light name="lamp_centre" pos="0 -0.6 1.8" dir="0 0.3 -1" directional="false" castshadow="false"
           diffuse="0.5 0.5 0.5" specular="0.2 0.2 0.2" cutoff="70" exponent="2"/>
    <light name="lamp_right" pos="0.7 0.1 1.5" dir="-0.3 0 -1" directional="false" castshadow="false"
           diffuse="0.5 0.5 0.5" specular="0.2 0.2 0.2" cutoff="70" exponent="2"/>

    <geom name="floor" type="plane" pos="0 0 -0.72" size="1.6 1.2 0.4" material="floor"/>
    <geom name="wall" type="box" pos="0 1.1 0.3" size="3 0.02 2" material="wall" class="decor"/>

    <!-- Desk: top surface at z = 0. -->
    <geom name="desk_top" type="box" pos="0 0 -0.025" size="0.62 0.42 0.025" material="desk"/>
    <geom name="desk_leg_fl" type="box" pos="-0.56 -0.36 -0.37" size="0.03 0.03 0.33" material="leg" class="decor"/>
    <geom name="desk_leg_fr" type="box" pos="0.56 -0.36 -0.37" size="0.03 0.03 0.33" material="leg" class="decor"/>
    <geom name="desk_leg_bl" type="box" pos="-0.56 0.36 -0.37" size="0.03 0.03 0.33" material="leg" class="decor"/>
    <geom name="desk_leg_br" type="box" pos="0.56 0.36 -0.37" size="0.03 0.03 0.33" material="leg" class="decor"/>

    <!-- TV at the back right, tilted back to face the camera. The screen is a thin box whose local
         z axis is its normal, so the 2-D texture maps onto its front face. -->
    <body name="tv" pos="0.3 0.3 0">
      <geom name="tv_foot" type="box" pos="0 0 0.008" size="0.1 0.06 0.008" material="tv_frame"/>
      <geom name="tv_pole" type="cylinder" fromto="0 0 0 0 0 0.12" size="0.018" material="tv_frame"/>
      <body name="tv_panel" pos="0 0 0.27" euler="1.2 0 0">
        <geom name="tv_bezel" type="box" size="0.23 0.17 0.015" material="tv_frame"/>
        <geom name="tv_screen" type="box" pos="0 0 0.0155" size="0.21 0.155 0.001"
              material="tv_screen" class="decor"/>
      </body>
    </body>

    <!-- Green button at the front right: housing plus a spring-loaded cap (20 mm travel). -->
    <body name="button_housing" pos="0.2 -0.12 0">
      <geom name="button_housing" type="cylinder" pos="0 0 0.01" size="0.06 0.01" material="button_housing"/>
      <body name="green_button" pos="0 0 0.02" gravcomp="1">
        <joint name="green_button" type="slide" axis="0 0 1" range="-0.02 0" stiffness="150"
               springref="0.006" damping="3"/>
        <geom name="green_button" type="cylinder" pos="0 0 0.015" size="0.045 0.015" mass="0.05"
              material="green_button"/>
      </body>
    </body>

    <!-- Arm at the back left. Shoulder at z = 0.18; links 0.3 m; wrist-to-fingertip 0.16 m. -->
    <body name="arm_base" pos="-0.15 0.28 0">
      <geom name="pedestal" type="cylinder" fromto="0 0 0 0 0 0.12" size="0.07" material="joint" mass="3"/>
      <body name="turret" pos="0 0 0.12" gravcomp="1">
        <joint name="yaw" type="hinge" axis="0 0 1" range="-3.1 3.1" class="arm"/>
        <geom name="turret" type="cylinder" fromto="0 0 0 0 0 0.06" size="0.055" material="arm" mass="1"/>
        <body name="upper_arm" pos="0 0 0.06" gravcomp="1">
          <joint name="shoulder" type="hinge" axis="0 -1 0" range="-1.2 2.6" class="arm"/>
          <geom name="shoulder" type="cylinder" fromto="0 -0.05 0 0 0.05 0" size="0.05" material="joint"
                mass="0.3"/>
          <geom name="upper_arm" class="arm" fromto="0 0 0 0.3 0 0" size="0.035"/>
          <body name="forearm" pos="0.3 0 0" gravcomp="1">
            <joint name="elbow" type="hinge" axis="0 -1 0" range="-2.9 0.3" class="arm"/>
            <geom name="elbow" type="cylinder" fromto="0 -0.04 0 0 0.04 0" size="0.04" material="joint"
                  mass="0.2"/>
            <geom name="forearm" class="arm" fromto="0 0 0 0.3 0 0" size="0.028"/>
            <body name="wrist" pos="0.3 0 0" gravcomp="1">
              <joint name="wrist_pitch" type="hinge" axis="0 -1 0" range="-3.0 3.0" class="arm"/>
              <geom name="wrist" type="cylinder" fromto="0 -0.032 0 0 0.032 0" size="0.032" material="joint"
                    mass="0.15"/>
              <body name="hand" pos="0 0 -0.03" gravcomp="1">
                <joint name="wrist_roll" type="hinge" axis="0 0 1" range="-1.6 1.6" class="arm"/>
                <geom name="hand_link" class="arm" fromto="0 0 0 0 0 -0.05" size="0.022"/>
                <geom name="palm" type="box" pos="0 0 -0.06" size="0.055 0.022 0.012" material="joint"
                      mass="0.15"/>
                <body name="finger_left" pos="0 0 -0.072" gravcomp="1">
                  <joint name="finger_left" axis="1 0 0" range="0 0.04" class="finger"/>
                  <geom name="finger_left" class="finger" pos="0.008 0 -0.029" size="0.008 0.016 0.029"/>
                </body>
                <body name="finger_right" pos="0 0 -0.072" gravcomp="1">
                  <joint name="finger_right" axis="-1 0 0" range="0 0.04" class="finger"/>
                  <geom name="finger_right" class="finger" pos="-0.008 0 -0.029" size="0.008 0.016 0.029"/>
                </body>
                <site name="end_effector" pos="0 0 -0.13" size="0.01" rgba="1 0 0 0"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <!-- The cap slides into its housing; the pedestal may touch the shoulder when the arm folds. -->
    <exclude body1="button_housing" body2="green_button"/>
    <exclude body1="arm_base" body2="upper_arm"/>
  </contact>

  <actuator>
    <position name="yaw" joint="yaw" class="arm"/>
    <position name="shoulder" joint="shoulder" class="arm"/>
    <position name="elbow" joint="elbow" class="arm"/>
    <position name="wrist_pitch" joint="wrist_pitch" class="arm" kp="300" kv="8"/>
    <position name="wrist_roll" joint="wrist_roll" class="arm" kp="60" kv="2"/>
    <position name="finger_left" joint="finger_left" class="finger"/>
    <position name="finger_right" joint="finger_right" class="finger"/>
  </actuator>
</mujoco>
