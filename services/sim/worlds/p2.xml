<!-- p2: the localisation world (the paper's Fig. 8). Four rooms of 0.6 m x 0.6 m joined by four
     12 cm doors in a ring. Door positions differ from room to room, and two rooms hold an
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
    <!-- outer walls: inner faces at x, y = +-0.60 -->
    <geom name="wall_n" class="wall" pos="0 0.61 0.025" size="0.62 0.01 0.025"/>
    <geom name="wall_s" class="wall" pos="0 -0.61 0.025" size="0.62 0.01 0.025"/>
    <geom name="wall_e" class="wall" pos="0.61 0 0.025" size="0.01 0.60 0.025"/>
    <geom name="wall_w" class="wall" pos="-0.61 0 0.025" size="0.01 0.60 0.025"/>
    <!-- wall x = 0 with doors at y in [0.3525, 0.4725] (rooms 1-2) and [-0.36, -0.24] (rooms 3-4) -->
    <geom name="wall_x0_s" class="wall" pos="0.0000 -0.4800 0.0250" size="0.0100 0.1200 0.0250"/>
    <geom name="wall_x0_m" class="wall" pos="0.0000 0.0562 0.0250" size="0.0100 0.2963 0.0250"/>
    <geom name="wall_x0_n" class="wall" pos="0.0000 0.5363 0.0250" size="0.0100 0.0638 0.0250"/>
    <!-- wall y = 0 with doors at x in [-0.51, -0.39] (rooms 1-3) and [0.165, 0.285] (rooms 2-4) -->
    <geom name="wall_y0_w" class="wall" pos="-0.5550 0.0000 0.0250" size="0.0450 0.0100 0.0250"/>
    <geom name="wall_y0_m" class="wall" pos="-0.1125 0.0000 0.0250" size="0.2775 0.0100 0.0250"/>
    <geom name="wall_y0_e" class="wall" pos="0.4425 0.0000 0.0250" size="0.1575 0.0100 0.0250"/>
    <!-- obstacles -->
    <geom name="pillar_room2" type="cylinder" pos="0.3900 0.2700 0.0250" size="0.0225 0.0250" rgba="0.8 0.3 0.3 1"/>
    <geom name="box_room3" class="wall" pos="-0.3000 -0.3750 0.0250" size="0.0300 0.0300 0.0250" rgba="0.3 0.3 0.8 1"/>
  </worldbody>
</mujoco>
