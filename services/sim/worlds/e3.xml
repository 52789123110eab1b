<!-- e3: the SINAR world with identical areas (the paper's Fig. 6(b)): 7 x 5 cells of 12.5 cm without loops, 6 of them solid, 29 points; two areas of 2 x 3 cells, one 37.5 cm east of the other, have the same walls and the same ways in and out, so that driving through one looks like driving through the other. Made by make_sinar_worlds.py; see e3.toml. -->
<mujoco model="e3">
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
    <geom name="floor" type="plane" size="0.5375 0.4125 0.01" rgba="0.92 0.92 0.92 1"/>
    <geom name="wall_n" class="wall" pos="0.0000 0.3175 0.025" size="0.4475 0.0050 0.025"/>
    <geom name="wall_s" class="wall" pos="0.0000 -0.3175 0.025" size="0.4475 0.0050 0.025"/>
    <geom name="wall_e" class="wall" pos="0.4425 0.0000 0.025" size="0.0050 0.3125 0.025"/>
    <geom name="wall_w" class="wall" pos="-0.4425 0.0000 0.025" size="0.0050 0.3125 0.025"/>
    <geom name="wall_v0_0" class="wall" pos="-0.3125 -0.1875 0.025" size="0.0050 0.1300 0.025"/>
    <geom name="wall_v0_3" class="wall" pos="-0.3125 0.1875 0.025" size="0.0050 0.1300 0.025"/>
    <geom name="wall_v1_3" class="wall" pos="-0.1875 0.1250 0.025" size="0.0050 0.0675 0.025"/>
    <geom name="wall_v2_0" class="wall" pos="-0.0625 -0.2500 0.025" size="0.0050 0.0675 0.025"/>
    <geom name="wall_v2_2" class="wall" pos="-0.0625 0.0000 0.025" size="0.0050 0.0675 0.025"/>
    <geom name="wall_v2_4" class="wall" pos="-0.0625 0.2500 0.025" size="0.0050 0.0675 0.025"/>
    <geom name="wall_v3_0" class="wall" pos="0.0625 -0.1875 0.025" size="0.0050 0.1300 0.025"/>
    <geom name="wall_v3_3" class="wall" pos="0.0625 0.1250 0.025" size="0.0050 0.0675 0.025"/>
    <geom name="wall_v4_3" class="wall" pos="0.1875 0.1250 0.025" size="0.0050 0.0675 0.025"/>
    <geom name="wall_v5_0" class="wall" pos="0.3125 -0.2500 0.025" size="0.0050 0.0675 0.025"/>
    <geom name="wall_v5_2" class="wall" pos="0.3125 0.0000 0.025" size="0.0050 0.0675 0.025"/>
    <geom name="wall_v5_4" class="wall" pos="0.3125 0.2500 0.025" size="0.0050 0.0675 0.025"/>
    <geom name="wall_h0_0" class="wall" pos="-0.3750 -0.1875 0.025" size="0.0675 0.0050 0.025"/>
    <geom name="wall_h2_0" class="wall" pos="-0.0625 -0.1875 0.025" size="0.1300 0.0050 0.025"/>
    <geom name="wall_h5_0" class="wall" pos="0.3125 -0.1875 0.025" size="0.1300 0.0050 0.025"/>
    <geom name="wall_h1_1" class="wall" pos="-0.2500 -0.0625 0.025" size="0.0675 0.0050 0.025"/>
    <geom name="wall_h4_1" class="wall" pos="0.1250 -0.0625 0.025" size="0.0675 0.0050 0.025"/>
    <geom name="wall_h1_2" class="wall" pos="-0.1875 0.0625 0.025" size="0.1300 0.0050 0.025"/>
    <geom name="wall_h4_2" class="wall" pos="0.2500 0.0625 0.025" size="0.1925 0.0050 0.025"/>
    <geom name="wall_h1_3" class="wall" pos="-0.2500 0.1875 0.025" size="0.0675 0.0050 0.025"/>
    <geom name="wall_h4_3" class="wall" pos="0.1250 0.1875 0.025" size="0.0675 0.0050 0.025"/>
    <geom name="wall_h6_3" class="wall" pos="0.3750 0.1875 0.025" size="0.0675 0.0050 0.025"/>
    <geom name="block_0_0" class="wall" pos="-0.3750 -0.2500 0.025" size="0.0575 0.0575 0.025"/>
    <geom name="block_1_3" class="wall" pos="-0.2500 0.1250 0.025" size="0.0575 0.0575 0.025"/>
    <geom name="block_3_0" class="wall" pos="0.0000 -0.2500 0.025" size="0.0575 0.0575 0.025"/>
    <geom name="block_4_3" class="wall" pos="0.1250 0.1250 0.025" size="0.0575 0.0575 0.025"/>
    <geom name="block_6_0" class="wall" pos="0.3750 -0.2500 0.025" size="0.0575 0.0575 0.025"/>
    <geom name="block_6_4" class="wall" pos="0.3750 0.2500 0.025" size="0.0575 0.0575 0.025"/>
  </worldbody>
</mujoco>
