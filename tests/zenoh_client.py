#!/usr/bin/env python3
"""An independent Zenoh client (eclipse-zenoh, not echoloc's code) of a bridged sensor key.

    python3 tests/zenoh_client.py ENDPOINT KEY COUNT SECONDS [USER PASSWORD_FILE]

Connects as a peer to ENDPOINT (multicast scouting off; with USER, proving USER and the
password on PASSWORD_FILE's first line by Zenoh's user/password authentication), waits for the
peer (exit 1, "no peer", if none accepts it within SECONDS), subscribes to KEY
(a key expression: `echoloc/epuck-1/*` takes the robot's sensors and truth), prints "ready" (on
stderr), then decodes each sample on a key ending in `/sensors` from the CDR layout of
echoloc_msgs/msg/SensorFrame
(schemas/echoloc_msgs/msg/SensorFrame.msg: the 4-byte encapsulation header 00 01 00 00, then
uint64 seq, uint64 stamp_ns, uint32 num_ranges, uint32 num_actuators, float32[36] value, little
endian) and prints one JSON line per sample: seq, stamp_ns, the counts, the values, and the
attachment (the stream id) in hex. Exits 0 after COUNT samples, 1 if SECONDS pass first or a
sample is not that layout. A sample on a key with `/prediction/` in it is decoded as
echoloc_msgs/msg/Prediction (schemas/echoloc_msgs/msg/Prediction.msg) instead.
"""
import json
import struct
import sys
import time

import zenoh

LAYOUT = struct.Struct("<4sQQII36f")
# echoloc_msgs/msg/Prediction: seq, frame_seq, stamp_ns (uint64), task, num_classes (uint32),
# winner (int32), frames_covered (uint32), updates (uint64), float32[64] scores.
PREDICTION = struct.Struct("<4sQQQIIiIQ64f")


def main():
    endpoint, key, count, seconds = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")
    if len(sys.argv) > 5:
        with open(sys.argv[6]) as f:
            password = f.readline().strip()
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(sys.argv[5]))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    session = zenoh.open(conf)
    deadline = time.time() + seconds
    while not list(session.info.peers_zid()):
        if time.time() > deadline:
            print(f"no peer on {endpoint} within {seconds} s", file=sys.stderr)
            return 1
        time.sleep(0.02)
    sub = session.declare_subscriber(key)
    print("ready", file=sys.stderr, flush=True)
    got = 0
    while got < count:
        if time.time() > deadline:
            print(f"{got} of {count} samples within {seconds} s", file=sys.stderr)
            return 1
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.001)
            continue
        data = sample.payload.to_bytes()
        attachment = sample.attachment.to_bytes().hex() if sample.attachment is not None else None
        if "/prediction/" in str(sample.key_expr):
            if len(data) != PREDICTION.size:
                print(f"a prediction of {len(data)} bytes, expected {PREDICTION.size}", file=sys.stderr)
                return 1
            (header, seq, frame_seq, stamp, task, classes, winner, covered, updates,
             *scores) = PREDICTION.unpack(data)
            if header != b"\x00\x01\x00\x00":
                print(f"encapsulation header {header.hex()}, expected 00010000", file=sys.stderr)
                return 1
            print(json.dumps({"seq": seq, "frame_seq": frame_seq, "stamp_ns": stamp,
                              "task": task, "num_classes": classes, "winner": winner,
                              "frames_covered": covered, "updates": updates,
                              "scores": scores, "attachment": attachment}), flush=True)
            got += 1
            continue
        if not str(sample.key_expr).endswith("/sensors"):
            continue
        if len(data) != LAYOUT.size:
            print(f"a sample of {len(data)} bytes, expected {LAYOUT.size}", file=sys.stderr)
            return 1
        header, seq, stamp, ranges, actuators, *values = LAYOUT.unpack(data)
        if header != b"\x00\x01\x00\x00":
            print(f"encapsulation header {header.hex()}, expected 00010000", file=sys.stderr)
            return 1
        print(json.dumps({"seq": seq, "stamp_ns": stamp, "num_ranges": ranges,
                          "num_actuators": actuators, "value": values,
                          "attachment": attachment}), flush=True)
        got += 1
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
