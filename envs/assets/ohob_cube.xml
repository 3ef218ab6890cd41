<!--
  One-hole one-ball (OHOB) patience cube, written for mbpo-jax (issue 3).

  SI units. A two-axis gimbal tilts a closed cube; the cube's floor is a 1.5 in x 1.5 in plate
  with a hole at its centre, and a 1/8 in steel ball rolls on it. Every parameter is explained in
  the docstring of envs/ohob_cube.py; the short version:

  * theta_x (outer hinge, world x) carries the gimbal ring and the cube; theta_y (inner hinge,
    ring's y) carries the cube. Right-handed: +theta_y lowers the +x edge, +theta_x raises the +y
    edge. Both pivots pass through the plate's top surface at the hole.
  * The ball moves on two slide joints along the plate's x and y axes: it stays in the plate
    plane (the cube's lid is one ball diameter above the plate), and the plate's four walls are
    the slides' limits, which is exact for a ball in a square box. Armature 2/5 m on each slide is
    the rotational inertia of a ball rolling without slipping (accel = 5/7 g sin(tilt)).
  * No geom collides (contype = conaffinity = 0): there is no collision detection at all, which
    keeps MJX fast and free of unsupported collision pairs. The hole is decided geometrically by
    the environment.
-->
<mujoco model="ohob_cube">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" gravity="0 0 -9.81" integrator="Euler"/>

  <default>
    <geom contype="0" conaffinity="0"/>
    <!-- 2x the timestep: the stiffest limit the solver integrates stably -->
    <joint solreflimit="0.004 1"/>
    <default class="tilt">
      <joint type="hinge" range="-0.5 0.5" stiffness="3.3e-3" damping="3.9e-4"/>
    </default>
    <default class="roll">
      <!-- limits: 0.75 in half-width of the plate minus the 1/16 in ball radius -->
      <joint type="slide" range="-0.0174625 0.0174625" armature="5.262e-5" damping="3.6e-5"/>
    </default>
    <default class="wall">
      <geom type="box" rgba="0.7 0.85 1 0.25"/>
    </default>
  </default>

  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>

  <worldbody>
    <light pos="0 0 0.3" dir="0 0 -1"/>
    <camera name="top" pos="0 -0.06 0.12" xyaxes="1 0 0 0 0.9 0.44"/>
    <body name="gimbal">
      <joint name="theta_x" class="tilt" axis="1 0 0"/>
      <!-- aluminium ring, 10 g -->
      <inertial pos="0 0 0" mass="0.01" diaginertia="4e-6 4e-6 8e-6"/>
      <geom type="cylinder" size="0.002 0.004" pos="0.0285 0 0" euler="0 1.5708 0" rgba="0.5 0.5 0.5 1"/>
      <geom type="cylinder" size="0.002 0.004" pos="-0.0285 0 0" euler="0 1.5708 0" rgba="0.5 0.5 0.5 1"/>
      <body name="cube">
        <joint name="theta_y" class="tilt" axis="0 1 0"/>
        <!-- 3 mm acrylic shell, 44 mm outside: 40 g, I = 5/18 m s^2, centred on the pivots -->
        <inertial pos="0 0 0" mass="0.04" diaginertia="2.2e-5 2.2e-5 2.2e-5"/>
        <!-- plate: four boxes framing the (square-drawn) hole; the hole itself is rendered dark -->
        <geom name="plate_px" type="box" size="0.00833 0.01905 0.0015" pos="0.01072 0 -0.0015" rgba="0.9 0.9 0.85 1"/>
        <geom name="plate_nx" type="box" size="0.00833 0.01905 0.0015" pos="-0.01072 0 -0.0015" rgba="0.9 0.9 0.85 1"/>
        <geom name="plate_py" type="box" size="0.00238 0.00833 0.0015" pos="0 0.01072 -0.0015" rgba="0.9 0.9 0.85 1"/>
        <geom name="plate_ny" type="box" size="0.00238 0.00833 0.0015" pos="0 -0.01072 -0.0015" rgba="0.9 0.9 0.85 1"/>
        <geom name="hole" type="cylinder" size="0.0023813 0.0015" pos="0 0 -0.0015" rgba="0.05 0.05 0.05 1"/>
        <geom name="wall_px" class="wall" size="0.0015 0.02205 0.0032" pos="0.02055 0 0.0017"/>
        <geom name="wall_nx" class="wall" size="0.0015 0.02205 0.0032" pos="-0.02055 0 0.0017"/>
        <geom name="wall_py" class="wall" size="0.01905 0.0015 0.0032" pos="0 0.02055 0.0017"/>
        <geom name="wall_ny" class="wall" size="0.01905 0.0015 0.0032" pos="0 -0.02055 0.0017"/>
        <geom name="lid" class="wall" size="0.02205 0.02205 0.0005" pos="0 0 0.0037"/>
        <!-- 1/8 in steel ball (radius 1/16 in = 1.5875 mm, 7850 kg/m^3): 0.1316 g -->
        <body name="ball" pos="0 0 0.0015875">
          <joint name="ball_x" class="roll" axis="1 0 0"/>
          <joint name="ball_y" class="roll" axis="0 1 0"/>
          <geom name="ball" type="sphere" size="0.0015875" mass="1.3155e-4" rgba="0.75 0.75 0.8 1"/>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <!-- a = [tau_y, tau_x]: order of the paper's action vector; 1 mN m at |a| = 1 -->
    <motor name="tau_y" joint="theta_y" gear="1e-3" ctrlrange="-1 1"/>
    <motor name="tau_x" joint="theta_x" gear="1e-3" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
