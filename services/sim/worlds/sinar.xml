<!-- The SINAR model, included by every SINAR world: a round body 4 cm across (echoloc's choice:
     the paper gives no size), moved by the simulator (a mocap body: the paper's 2D simulator has
     no dynamics). Heading +x. Its 17 distance sensors and colour sensors are rays cast from its
     rim at 2.5 cm height, every 11.25 degrees from -90 (right) to +90 (left); see
     services/sim/src/sinar.rs and the robot description (Robot::sinar). -->
<mujoco>
  <worldbody>
    <body name="sinar" mocap="true" pos="0 0 0">
      <geom name="sinar_body" type="cylinder" size="0.02 0.025" pos="0 0 0.025" rgba="0.8 0.2 0.2 1" contype="0" conaffinity="0"/>
      <geom name="sinar_nose" type="box" size="0.004 0.002 0.002" pos="0.016 0 0.051" rgba="0.1 0.1 0.1 1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
