<!-- The e-puck, included by every world. Heading +x, left +y, origin on the floor between the
     wheels. Webots' calibrated model and GCtronic's figures: body 71 mm diameter, 50 mm high,
     0.16 kg; wheels 20.5 mm radius on a 52 mm axle; top wheel speed 6.28 rad/s. -->
<mujoco>
  <default>
    <default class="epuck_wheel">
      <joint type="hinge" axis="0 1 0" damping="0.0001" armature="0.00001"/>
      <geom type="cylinder" size="0.0205 0.0015" zaxis="0 1 0" mass="0.005" friction="1 0.005 0.0001" rgba="0.1 0.1 0.1 1"/>
    </default>
    <default class="epuck_caster">
      <!-- frictionless sliders that keep the body level -->
      <geom type="sphere" size="0.003" condim="1" priority="1" mass="0.001" rgba="0.5 0.5 0.5 1"/>
    </default>
    <default class="epuck_ir">
      <site type="sphere" size="0.002" rgba="1 0 0 1"/>
    </default>
  </default>

  <worldbody>
    <body name="epuck" pos="0 0 0">
      <freejoint name="base"/>
      <geom name="chassis" type="cylinder" size="0.0355 0.0235" pos="0 0 0.0265" mass="0.148" rgba="0.2 0.6 0.2 1"/>
      <geom name="caster_front" class="epuck_caster" pos=" 0.025 0 0.003"/>
      <geom name="caster_back" class="epuck_caster" pos="-0.025 0 0.003"/>
      <body name="left_wheel" pos="0 0.026 0.0205">
        <joint name="left_wheel" class="epuck_wheel"/>
        <geom name="left_wheel" class="epuck_wheel"/>
      </body>
      <body name="right_wheel" pos="0 -0.026 0.0205">
        <joint name="right_wheel" class="epuck_wheel"/>
        <geom name="right_wheel" class="epuck_wheel"/>
      </body>
      <!-- IR sensors at 33 mm height, positions (mm) and headings from Webots' e-puck:
           a rangefinder looks along its site's +z axis, so zaxis = (cos a, sin a, 0). -->
      <site name="ps0" class="epuck_ir" pos=" 0.030 -0.010 0.033" zaxis=" 0.95528 -0.29571 0"/>
      <site name="ps1" class="epuck_ir" pos=" 0.022 -0.025 0.033" zaxis=" 0.69591 -0.71813 0"/>
      <site name="ps2" class="epuck_ir" pos=" 0.000 -0.031 0.033" zaxis=" 0 -1 0"/>
      <site name="ps3" class="epuck_ir" pos="-0.030 -0.015 0.033" zaxis="-0.87882 -0.47716 0"/>
      <site name="ps4" class="epuck_ir" pos="-0.030  0.015 0.033" zaxis="-0.87631  0.48175 0"/>
      <site name="ps5" class="epuck_ir" pos=" 0.000  0.031 0.033" zaxis=" 0 1 0"/>
      <site name="ps6" class="epuck_ir" pos=" 0.022  0.025 0.033" zaxis=" 0.69717  0.71691 0"/>
      <site name="ps7" class="epuck_ir" pos=" 0.030  0.010 0.033" zaxis=" 0.95579  0.29404 0"/>
    </body>
  </worldbody>

  <actuator>
    <velocity name="left_motor" joint="left_wheel" kv="0.01" ctrlrange="-6.28 6.28" forcerange="-0.05 0.05"/>
    <velocity name="right_motor" joint="right_wheel" kv="0.01" ctrlrange="-6.28 6.28" forcerange="-0.05 0.05"/>
  </actuator>

  <sensor>
    <rangefinder name="ps0" site="ps0"/>
    <rangefinder name="ps1" site="ps1"/>
    <rangefinder name="ps2" site="ps2"/>
    <rangefinder name="ps3" site="ps3"/>
    <rangefinder name="ps4" site="ps4"/>
    <rangefinder name="ps5" site="ps5"/>
    <rangefinder name="ps6" site="ps6"/>
    <rangefinder name="ps7" site="ps7"/>
  </sensor>
</mujoco>
