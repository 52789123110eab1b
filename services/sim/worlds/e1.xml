<!-- e1: the SINAR events world (the paper's Fig. 3(b)): a corridor 1 m x 20 cm with a yellow
     target at each end, put back in turn as the robot captures them, a gate 8 cm wide in
     the middle, off-centre, that a blinking obstacle closes at random intervals, and a
     bump on the north wall before the east end. Made by make_sinar_worlds.py; see e1.toml. -->
<mujoco model="e1">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01"/>
  <include file="sinar.xml"/>
  <default>
    <default class="wall">
      <geom type="box" rgba="0.15 0.3 0.8 1"/>
    </default>
  </default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="0.6 0.2 0.01" rgba="0.92 0.92 0.92 1"/>
    <geom name="wall_n" class="wall" pos="0.0000 0.1050 0.025" size="0.5100 0.0050 0.025"/>
    <geom name="wall_s" class="wall" pos="0.0000 -0.1050 0.025" size="0.5100 0.0050 0.025"/>
    <geom name="wall_e" class="wall" pos="0.5050 0.0000 0.025" size="0.0050 0.1000 0.025"/>
    <geom name="wall_w" class="wall" pos="-0.5050 0.0000 0.025" size="0.0050 0.1000 0.025"/>
    <geom name="gate_n" class="wall" pos="0.0000 0.0900 0.025" size="0.0100 0.0100 0.025"/>
    <geom name="gate_s" class="wall" pos="0.0000 -0.0500 0.025" size="0.0100 0.0500 0.025"/>
    <geom name="bump" class="wall" pos="0.3000 0.0800 0.025" size="0.0500 0.0200 0.025"/>
    <body name="blinker" mocap="true" pos="0 0.0400 0.025">
      <geom type="box" size="0.01 0.0400 0.025" rgba="0.1 0.2 0.6 1"/>
    </body>
    <body name="target_east" mocap="true" pos="0.4850 0 0.025">
      <geom type="box" size="0.01 0.04 0.025" rgba="0.95 0.85 0.1 1"/>
    </body>
    <body name="target_west" mocap="true" pos="-0.4850 0 0.025">
      <geom type="box" size="0.01 0.04 0.025" rgba="0.95 0.85 0.1 1"/>
    </body>
  </worldbody>
</mujoco>
