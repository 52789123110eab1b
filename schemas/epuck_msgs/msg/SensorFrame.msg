# What the e-puck senses in one frame: 8 IR proximities and 2 wheel speeds.
# The field layout is also the Rust #[repr(C)] layout of echoloc_schemas::SensorFrame
# (natural alignment, no padding), so a sample's bytes after the CDR header are this message.

# Sequence number: +1 per frame period from its publisher, first frame 0. A period without a
# frame (a hardware link outage) leaves a gap; the simulator never does.
uint64 seq
# Time the frame was sensed, ns (physics time in the simulator, Unix time on hardware).
uint64 stamp_ns
# IR proximity per sensor ps0..ps7, in [0, 1]: 0 = nothing in range, 1 = touching.
float32[8] proximity
# Measured wheel angular speed, rad/s, [left, right]; positive drives forward.
float32[2] wheel_speed
