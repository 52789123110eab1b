<!-- e2: the SINAR localisation maze (the paper's Fig. 6(a)): 8 x 8 cells of 25 cm with 24 cm corridors that all lie on loops (no dead ends); 64 points. Made by make_sinar_worlds.py; see e2.toml. -->
<mujoco model="e2">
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
    <geom name="floor" type="plane" size="1.1 1.1 0.01" rgba="0.92 0.92 0.92 1"/>
    <geom name="wall_n" class="wall" pos="0.0000 1.0050 0.025" size="1.0100 0.0050 0.025"/>
    <geom name="wall_s" class="wall" pos="0.0000 -1.0050 0.025" size="1.0100 0.0050 0.025"/>
    <geom name="wall_e" class="wall" pos="1.0050 0.0000 0.025" size="0.0050 1.0000 0.025"/>
    <geom name="wall_w" class="wall" pos="-1.0050 0.0000 0.025" size="0.0050 1.0000 0.025"/>
    <geom name="wall_v0_3" class="wall" pos="-0.7500 0.0000 0.025" size="0.0050 0.2550 0.025"/>
    <geom name="wall_v1_2" class="wall" pos="-0.5000 -0.2500 0.025" size="0.0050 0.2550 0.025"/>
    <geom name="wall_v2_1" class="wall" pos="-0.2500 -0.6250 0.025" size="0.0050 0.1300 0.025"/>
    <geom name="wall_v2_3" class="wall" pos="-0.2500 0.2500 0.025" size="0.0050 0.5050 0.025"/>
    <geom name="wall_v3_2" class="wall" pos="0.0000 0.1250 0.025" size="0.0050 0.6300 0.025"/>
    <geom name="wall_v4_0" class="wall" pos="0.2500 -0.8750 0.025" size="0.0050 0.1300 0.025"/>
    <geom name="wall_v4_2" class="wall" pos="0.2500 -0.3750 0.025" size="0.0050 0.1300 0.025"/>
    <geom name="wall_v4_7" class="wall" pos="0.2500 0.8750 0.025" size="0.0050 0.1300 0.025"/>
    <geom name="wall_v5_5" class="wall" pos="0.5000 0.5000 0.025" size="0.0050 0.2550 0.025"/>
    <geom name="wall_v6_2" class="wall" pos="0.7500 -0.3750 0.025" size="0.0050 0.1300 0.025"/>
    <geom name="wall_v6_4" class="wall" pos="0.7500 0.1250 0.025" size="0.0050 0.1300 0.025"/>
    <geom name="wall_h1_0" class="wall" pos="-0.6250 -0.7500 0.025" size="0.1300 0.0050 0.025"/>
    <geom name="wall_h3_0" class="wall" pos="-0.1250 -0.7500 0.025" size="0.1300 0.0050 0.025"/>
    <geom name="wall_h1_1" class="wall" pos="-0.5000 -0.5000 0.025" size="0.2550 0.0050 0.025"/>
    <geom name="wall_h6_2" class="wall" pos="0.6250 -0.2500 0.025" size="0.1300 0.0050 0.025"/>
    <geom name="wall_h5_3" class="wall" pos="0.3750 0.0000 0.025" size="0.1300 0.0050 0.025"/>
    <geom name="wall_h1_4" class="wall" pos="-0.5000 0.2500 0.025" size="0.2550 0.0050 0.025"/>
    <geom name="wall_h4_4" class="wall" pos="0.1250 0.2500 0.025" size="0.1300 0.0050 0.025"/>
    <geom name="wall_h0_5" class="wall" pos="-0.7500 0.5000 0.025" size="0.2550 0.0050 0.025"/>
    <geom name="wall_h5_5" class="wall" pos="0.6250 0.5000 0.025" size="0.3800 0.0050 0.025"/>
    <geom name="wall_h1_6" class="wall" pos="-0.6250 0.7500 0.025" size="0.1300 0.0050 0.025"/>
  </worldbody>
</mujoco>
