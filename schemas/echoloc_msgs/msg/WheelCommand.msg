# Wheel speeds for an e-puck to drive at (epuck-bridge --drive topic follows them).
# The field layout is also the Rust #[repr(C)] layout of echoloc_schemas::WheelCommand
# (natural alignment, no padding), so a sample's bytes after the CDR header are this message.

# Sequence number: +1 per command from its publisher, first command 0.
uint64 seq
# Time the command was issued, ns (Unix time).
uint64 stamp_ns
# Wheel angular speed to drive at, rad/s, [left, right]; positive drives forward; |v| <= 6.28.
float32[2] wheel_speed
