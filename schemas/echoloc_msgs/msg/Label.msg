# A teaching label: the class of a run of raw frames, for a reservoir service that learns online
# (echoloc/teach/<task>).

# Sequence number: +1 per label from its publisher, first label 0.
uint64 seq
# stamp_ns of the last raw SensorFrame it labels, ns (a recording keeps labels in time with frames).
uint64 stamp_ns
# seq of the first raw SensorFrame it labels.
uint64 first_frame
# seq of the last raw SensorFrame it labels (inclusive; >= first_frame). A publisher's labels cover
# frames in order: each starts after the last one ended.
uint64 last_frame
# Task: 0 = events, 1 = locations, 2 = rooms.
uint32 task
# Class index in the task's class list, or -1 for none (no event / in no room).
int32 label
