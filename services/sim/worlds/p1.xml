<!-- p1: the event-detection world (the paper's Fig. 3(c)). A ring corridor 16 cm wide around a
     central block, 1.2 m x 0.52 m inside. Two bumps on the outer wall at x = -0.26 break the
     180-degree symmetry; otherwise every stretch of corridor looks like every other one to 5 cm
     IR sensors. The decision line is x = 0. See p1.toml for points, events and speeds. -->
<mujoco model="p1">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicit"/>
  <include file="epuck.xml"/>
  <default>
    <default class="wall">
      <geom type="box" rgba="0.75 0.75 0.75 1" friction="0.5 0.005 0.0001"/>
    </default>
  </default>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1"/>
    <geom name="floor" type="plane" size="0.8 0.5 0.01" rgba="0.92 0.92 0.92 1"/>
    <!-- outer walls: inner faces at x = +-0.60, y = +-0.26; 5 cm high -->
    <geom name="wall_n" class="wall" pos="0 0.27 0.025" size="0.62 0.01 0.025"/>
    <geom name="wall_s" class="wall" pos="0 -0.27 0.025" size="0.62 0.01 0.025"/>
    <geom name="wall_e" class="wall" pos="0.61 0 0.025" size="0.01 0.26 0.025"/>
    <geom name="wall_w" class="wall" pos="-0.61 0 0.025" size="0.01 0.26 0.025"/>
    <!-- central block: faces at x = +-0.44, y = +-0.10 -->
    <geom name="block" class="wall" pos="0 0 0.025" size="0.44 0.10 0.025"/>
    <!-- bumps on the outer wall, 8 cm long, 3 cm deep (faces at y = +-0.23) -->
    <geom name="bump_n" class="wall" pos="-0.26 0.245 0.025" size="0.04 0.015 0.025"/>
    <geom name="bump_s" class="wall" pos="-0.26 -0.245 0.025" size="0.04 0.015 0.025"/>
  </worldbody>
</mujoco>
