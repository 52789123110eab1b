# Ground truth that only a simulator knows, for the sensor frame with the same seq.

# Sequence number of the SensorFrame this truth belongs to.
uint64 seq
# Stamp of that SensorFrame, ns.
uint64 stamp_ns
# Robot position in the world frame, m.
float64 x
float64 y
# Robot heading (yaw) in the world frame, rad, in (-pi, pi]; 0 = +x, counter-clockwise positive.
float64 heading
# Linear speed along the heading, m/s.
float64 linear_speed
# Index of the event happening now in the world's event list, or -1 for none.
int32 event
# Index of the nearest labelled point in the world's point list.
int32 location
# Index of the room containing the robot in the world's room list, or -1 if outside every room.
int32 room
# 1 from a kidnapping (teleport) until the robot reaches the next point of its path, else 0.
uint8 kidnapped
# Always 0; keeps the layout free of padding.
uint8[3] reserved
