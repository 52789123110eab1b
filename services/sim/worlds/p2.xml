<!-- p2: the localisation world (the paper's Fig. 8). Four rooms of 0.8 m x 0.8 m joined by four
     16 cm doors in a ring. Door positions differ from room to room, and two rooms hold an
     obstacle (a pillar in room 2, a box in room 3), so the world has no symmetry; but in most
     places the walls are beyond the 15 cm IR range, and rooms look alike locally. See p2.toml. -->
<mujoco model="p2">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicit"/>
  <include file="epuck.xml"/>
  <default>
    <default class="wall">
      <geom type="box" rgba="0.75 0.75 0.75 1" friction="0.5 0.005 0.0001"/>
    </default>
  </default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="1 1 0.01" rgba="0.92 0.92 0.92 1"/>
    <!-- outer walls: inner faces at x, y = +-0.80 -->
    <geom name="wall_n" class="wall" pos="0 0.81 0.025" size="0.82 0.01 0.025"/>
    <geom name="wall_s" class="wall" pos="0 -0.81 0.025" size="0.82 0.01 0.025"/>
    <geom name="wall_e" class="wall" pos="0.81 0 0.025" size="0.01 0.80 0.025"/>
    <geom name="wall_w" class="wall" pos="-0.81 0 0.025" size="0.01 0.80 0.025"/>
    <!-- wall x = 0 with doors at y in [0.47, 0.63] (rooms 1-2) and [-0.48, -0.32] (rooms 3-4) -->
    <geom name="wall_x0_s" class="wall" pos="0 -0.64 0.025" size="0.01 0.16 0.025"/>
    <geom name="wall_x0_m" class="wall" pos="0 0.075 0.025" size="0.01 0.395 0.025"/>
    <geom name="wall_x0_n" class="wall" pos="0 0.715 0.025" size="0.01 0.085 0.025"/>
    <!-- wall y = 0 with doors at x in [-0.68, -0.52] (rooms 1-3) and [0.22, 0.38] (rooms 2-4) -->
    <geom name="wall_y0_w" class="wall" pos="-0.74 0 0.025" size="0.06 0.01 0.025"/>
    <geom name="wall_y0_m" class="wall" pos="-0.15 0 0.025" size="0.37 0.01 0.025"/>
    <geom name="wall_y0_e" class="wall" pos="0.59 0 0.025" size="0.21 0.01 0.025"/>
    <!-- obstacles -->
    <geom name="pillar_room2" type="cylinder" pos="0.52 0.36 0.025" size="0.03 0.025" rgba="0.8 0.3 0.3 1"/>
    <geom name="box_room3" class="wall" pos="-0.40 -0.50 0.025" size="0.04 0.04 0.025" rgba="0.3 0.3 0.8 1"/>
  </worldbody>
</mujoco>
