<!-- e2-moving: e2 with 11 slowly moving obstacles (the paper's E2 with moving obstacles). Made by make_sinar_worlds.py; see e2-moving.toml. -->
<mujoco model="e2-moving">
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
    <geom name="floor" type="plane" size="0.6 0.6 0.01" rgba="0.92 0.92 0.92 1"/>
    <geom name="wall_n" class="wall" pos="0.0000 0.5050 0.025" size="0.5100 0.0050 0.025"/>
    <geom name="wall_s" class="wall" pos="0.0000 -0.5050 0.025" size="0.5100 0.0050 0.025"/>
    <geom name="wall_e" class="wall" pos="0.5050 0.0000 0.025" size="0.0050 0.5000 0.025"/>
    <geom name="wall_w" class="wall" pos="-0.5050 0.0000 0.025" size="0.0050 0.5000 0.025"/>
    <geom name="wall_v0_3" class="wall" pos="-0.3750 0.0000 0.025" size="0.0050 0.1300 0.025"/>
    <geom name="wall_v0_7" class="wall" pos="-0.3750 0.4375 0.025" size="0.0050 0.0675 0.025"/>
    <geom name="wall_v1_2" class="wall" pos="-0.2500 -0.1250 0.025" size="0.0050 0.1300 0.025"/>
    <geom name="wall_v2_1" class="wall" pos="-0.1250 -0.3125 0.025" size="0.0050 0.0675 0.025"/>
    <geom name="wall_v2_3" class="wall" pos="-0.1250 0.1250 0.025" size="0.0050 0.2550 0.025"/>
    <geom name="wall_v3_2" class="wall" pos="0.0000 0.0625 0.025" size="0.0050 0.3175 0.025"/>
    <geom name="wall_v4_0" class="wall" pos="0.1250 -0.4375 0.025" size="0.0050 0.0675 0.025"/>
    <geom name="wall_v4_2" class="wall" pos="0.1250 -0.1875 0.025" size="0.0050 0.0675 0.025"/>
    <geom name="wall_v4_7" class="wall" pos="0.1250 0.4375 0.025" size="0.0050 0.0675 0.025"/>
    <geom name="wall_v5_0" class="wall" pos="0.2500 -0.4375 0.025" size="0.0050 0.0675 0.025"/>
    <geom name="wall_v5_5" class="wall" pos="0.2500 0.2500 0.025" size="0.0050 0.1300 0.025"/>
    <geom name="wall_v6_0" class="wall" pos="0.3750 -0.4375 0.025" size="0.0050 0.0675 0.025"/>
    <geom name="wall_v6_2" class="wall" pos="0.3750 -0.1875 0.025" size="0.0050 0.0675 0.025"/>
    <geom name="wall_v6_4" class="wall" pos="0.3750 0.0625 0.025" size="0.0050 0.0675 0.025"/>
    <geom name="wall_v6_7" class="wall" pos="0.3750 0.4375 0.025" size="0.0050 0.0675 0.025"/>
    <geom name="wall_h0_0" class="wall" pos="-0.3750 -0.3750 0.025" size="0.1300 0.0050 0.025"/>
    <geom name="wall_h3_0" class="wall" pos="-0.0625 -0.3750 0.025" size="0.0675 0.0050 0.025"/>
    <geom name="wall_h1_1" class="wall" pos="-0.2500 -0.2500 0.025" size="0.1300 0.0050 0.025"/>
    <geom name="wall_h4_1" class="wall" pos="0.0625 -0.2500 0.025" size="0.0675 0.0050 0.025"/>
    <geom name="wall_h6_1" class="wall" pos="0.3750 -0.2500 0.025" size="0.1300 0.0050 0.025"/>
    <geom name="wall_h1_2" class="wall" pos="-0.3125 -0.1250 0.025" size="0.0675 0.0050 0.025"/>
    <geom name="wall_h6_2" class="wall" pos="0.3125 -0.1250 0.025" size="0.0675 0.0050 0.025"/>
    <geom name="wall_h0_3" class="wall" pos="-0.4375 0.0000 0.025" size="0.0675 0.0050 0.025"/>
    <geom name="wall_h4_3" class="wall" pos="0.1250 0.0000 0.025" size="0.1300 0.0050 0.025"/>
    <geom name="wall_h7_3" class="wall" pos="0.4375 0.0000 0.025" size="0.0675 0.0050 0.025"/>
    <geom name="wall_h1_4" class="wall" pos="-0.1250 0.1250 0.025" size="0.2550 0.0050 0.025"/>
    <geom name="wall_h0_5" class="wall" pos="-0.3750 0.2500 0.025" size="0.1300 0.0050 0.025"/>
    <geom name="wall_h5_5" class="wall" pos="0.3125 0.2500 0.025" size="0.1925 0.0050 0.025"/>
    <geom name="wall_h1_6" class="wall" pos="-0.3125 0.3750 0.025" size="0.0675 0.0050 0.025"/>
    <!-- moving obstacles: mocap bodies the simulator moves along their paths -->
    <body name="mover1" mocap="true" pos="0.0625 -0.2700 0.025">
      <geom type="cylinder" size="0.01 0.025" rgba="0.1 0.2 0.6 1"/>
    </body>
    <body name="mover2" mocap="true" pos="-0.1050 -0.1875 0.025">
      <geom type="cylinder" size="0.01 0.025" rgba="0.1 0.2 0.6 1"/>
    </body>
    <body name="mover3" mocap="true" pos="-0.2300 -0.1875 0.025">
      <geom type="cylinder" size="0.01 0.025" rgba="0.1 0.2 0.6 1"/>
    </body>
    <body name="mover4" mocap="true" pos="0.0625 -0.0200 0.025">
      <geom type="cylinder" size="0.01 0.025" rgba="0.1 0.2 0.6 1"/>
    </body>
    <body name="mover5" mocap="true" pos="-0.3950 -0.3125 0.025">
      <geom type="cylinder" size="0.01 0.025" rgba="0.1 0.2 0.6 1"/>
    </body>
    <body name="mover6" mocap="true" pos="-0.0200 0.1875 0.025">
      <geom type="cylinder" size="0.01 0.025" rgba="0.1 0.2 0.6 1"/>
    </body>
    <body name="mover7" mocap="true" pos="-0.1450 0.1875 0.025">
      <geom type="cylinder" size="0.01 0.025" rgba="0.1 0.2 0.6 1"/>
    </body>
    <body name="mover8" mocap="true" pos="-0.4375 -0.3950 0.025">
      <geom type="cylinder" size="0.01 0.025" rgba="0.1 0.2 0.6 1"/>
    </body>
    <body name="mover9" mocap="true" pos="0.0625 0.0200 0.025">
      <geom type="cylinder" size="0.01 0.025" rgba="0.1 0.2 0.6 1"/>
    </body>
    <body name="mover10" mocap="true" pos="0.0200 0.1875 0.025">
      <geom type="cylinder" size="0.01 0.025" rgba="0.1 0.2 0.6 1"/>
    </body>
    <body name="mover11" mocap="true" pos="0.2300 0.3125 0.025">
      <geom type="cylinder" size="0.01 0.025" rgba="0.1 0.2 0.6 1"/>
    </body>
  </worldbody>
</mujoco>
