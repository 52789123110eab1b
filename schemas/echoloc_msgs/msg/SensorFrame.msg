# What a robot senses in one frame: its range sensors' readings, then its actuators', in the
# order and units of its robot description (the recording's `robot` metadata; on the bus, the
# sensor topic's `robot` attribute names it).
# The field layout is also the Rust #[repr(C)] layout of echoloc_schemas::SensorFrame
# (natural alignment, no padding), so a sample's bytes after the CDR header are this message.

# Sequence number: +1 per frame period from its publisher, first frame 0. A period without a
# frame (a hardware link outage) leaves a gap; the simulator never does.
uint64 seq
# Time the frame was sensed, ns (physics time in the simulator, Unix time on hardware).
uint64 stamp_ns
# Number of range sensor values: value[0 .. num_ranges - 1].
uint32 num_ranges
# Number of actuator values, after the range values; the rest of value is 0.
uint32 num_actuators
# The readings: per range sensor in the unit its description's `reads` gives (the e-puck's IR:
# proximity in [0, 1], 1 = touching; SINAR: distance, m), then per actuator in its `unit`
# (the e-puck's wheels: measured angular speed, rad/s, positive drives forward).
float32[36] value
