# One output of a reservoir inference service.

# Sequence number: the seq of the downsampled block it predicts (block k covers raw frames
# k*d_t .. (k+1)*d_t - 1), so a gap in seq is a block without a prediction.
uint64 seq
# seq of the last raw SensorFrame this prediction covers.
uint64 frame_seq
# stamp_ns of that raw SensorFrame, ns.
uint64 stamp_ns
# Task: 0 = events, 1 = locations, 2 = rooms.
uint32 task
# Number of classes of the model; scores[num_classes..] are 0.
uint32 num_classes
# Winner-take-all class index, or -1 for none (events only: every score negative).
int32 winner
# Raw frames this prediction stands for (the model's downsampling factor d_t).
uint32 frames_covered
# Online updates the readout had learned when it made this prediction (0: the model's readout as
# loaded). Updates are taken in block order, so the count says which taught blocks it knew.
uint64 updates
# Readout output per class (dimensionless; +1 = class, -1 = not the class after training).
float32[64] scores
