<!--
Distractor Cartpole (SPEC §4.3): two independent cart-poles on two rails and a light.

Physics of each cart-pole is dm_control's cartpole.xml (timestep .01, RK4, contacts off, slider
range ±1.8, pole capsule mass .1, motor gear 10). The physical geoms sit in group 3, which the
renderer does not draw; thicker massless copies (density 0, group 0) are drawn instead
(poles about 2.7x, carts 1.5x as thick as the physical geoms, the light box 1.6 x 0.36), so all
three factors stay legible even in a 32x32 frame without changing the dynamics.

Layout (x right, z up, camera on -y looking +y):
  z = 3.4  distractor cart (its pole swings in z ∈ [2.4, 4.4])
  z = 1.0  agent cart      (its pole swings in z ∈ [0.0, 2.0])
  z = -.3  light
-->
<mujoco model="cartpole-distractor">
  <option timestep="0.01" integrator="RK4">
    <!-- island: each cart's slider-limit constraint is solved on its own, so the carts never couple. -->
    <flag contact="disable" energy="enable" island="enable"/>
  </option>

  <visual>
    <headlight ambient=".4 .4 .4" diffuse=".8 .8 .8" specular="0.1 0.1 0.1"/>
    <map znear=".01"/>
    <quality shadowsize="2048"/>
  </visual>

  <asset>
    <texture name="skybox" type="skybox" builtin="gradient" rgb1=".4 .6 .8" rgb2="0 0 0" width="800" height="800"/>
    <texture name="grid" type="2d" builtin="checker" rgb1=".1 .2 .3" rgb2=".2 .3 .4" width="300" height="300"
             mark="edge" markrgb=".2 .3 .4"/>
    <material name="grid" texture="grid" texrepeat="1 1" texuniform="true" reflectance=".2"/>
    <material name="self" rgba=".7 .5 .3 1"/>
    <material name="decoration" rgba=".3 .5 .7 1"/>
  </asset>

  <default>
    <default class="physical">
      <geom group="3" material="self"/>
    </default>
    <default class="visual">
      <geom group="0" density="0" contype="0" conaffinity="0" material="self"/>
    </default>
    <default class="pole">
      <joint type="hinge" axis="0 1 0" damping="2e-6"/>
    </default>
    <default class="slider">
      <joint type="slide" limited="true" axis="1 0 0" range="-1.8 1.8" solreflimit=".08 1" damping="5e-4"/>
    </default>
  </default>

  <worldbody>
    <light name="light" pos="0 0 6"/>
    <!-- half-width 2.9 at the carts: a pole lying flat with its cart at the slider limit stays in view -->
    <camera name="fixed" pos="0 -7 2" zaxis="0 -1 0" fovy="45"/>
    <!-- a thin box, not a plane: MuJoCo draws planes as a fine grid, ~30% of the frame time here -->
    <geom name="floor" type="box" pos="0 0 -.65" size="8 8 .05" material="grid"/>

    <!-- agent cart-pole (reward-relevant, controlled) -->
    <geom name="rail" type="capsule" pos="0 .12 1" zaxis="1 0 0" size="0.035 2" material="decoration"/>
    <body name="cart" pos="0 0 1">
      <joint name="slider" class="slider"/>
      <geom name="cart" class="physical" type="box" size="0.2 0.15 0.1" mass="1"/>
      <geom name="cart_visual" class="visual" type="box" size="0.3 0.1 0.16"/>
      <body name="pole" childclass="pole">
        <joint name="hinge"/>
        <geom name="pole" class="physical" type="capsule" fromto="0 0 0 0 0 1" size="0.045" mass=".1"/>
        <geom name="pole_visual" class="visual" type="capsule" fromto="0 0 0 0 0 1" size="0.12"/>
      </body>
    </body>

    <!-- distractor cart-pole (reward-irrelevant, driven by its own random process) -->
    <geom name="distractor_rail" type="capsule" pos="0 .12 3.4" zaxis="1 0 0" size="0.035 2"
          material="decoration"/>
    <body name="distractor_cart" pos="0 0 3.4">
      <joint name="distractor_slider" class="slider"/>
      <geom name="distractor_cart" class="physical" type="box" size="0.2 0.15 0.1" mass="1"/>
      <geom name="distractor_cart_visual" class="visual" type="box" size="0.3 0.1 0.16"/>
      <body name="distractor_pole" childclass="pole">
        <joint name="distractor_hinge"/>
        <geom name="distractor_pole" class="physical" type="capsule" fromto="0 0 0 0 0 1" size="0.045"
              mass=".1"/>
        <geom name="distractor_pole_visual" class="visual" type="capsule" fromto="0 0 0 0 0 1" size="0.12"/>
      </body>
    </body>

    <!-- action-driven light (reward-irrelevant); its colour is set from the light state every step -->
    <geom name="light" type="box" pos="0 -.1 -.3" size="0.8 0.05 0.18" rgba=".1 .55 .1 1"/>
  </worldbody>

  <actuator>
    <motor name="slide" joint="slider" gear="10" ctrllimited="true" ctrlrange="-1 1"/>
    <motor name="distractor_slide" joint="distractor_slider" gear="10" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
