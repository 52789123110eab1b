# Where the world's moving bodies are after the SensorFrame with the same seq: each moving
# obstacle, blinking obstacle and target of the world (simulator ground truth, for a viewer;
# echoloc/bodies). Body i is the world's i-th moving body in the order of its metadata: its
# obstacles, then its blinkers, then its targets.

# Sequence number of the SensorFrame after which the bodies are here.
uint64 seq
# Stamp of that SensorFrame, ns.
uint64 stamp_ns
# Bodies the world has; the arrays' entries from count on are 0.
uint32 count
# Centre x of each body in the world frame, m.
float32[32] x
# Centre y of each body in the world frame, m.
float32[32] y
# Heading (yaw) of each body in the world frame, rad.
float32[32] yaw
# 1 where the body is in the world now, 0 while it is away (a blinker gone, a target not put
# out); an absent body's pose is its place in the world's MJCF.
uint8[32] present
# Always 0; keeps the layout free of padding.
uint8[4] reserved
