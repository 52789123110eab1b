#!/usr/bin/env python3
"""Writes the golden JSON of tests/golden/README.md from a recording of echoloc before robot
descriptions (topics /epuck/sensors and /epuck/truth, schema epuck_msgs/msg/SensorFrame).
Floats are written as strings, the shortest decimal that reads back as the same f64 (a JSON
number would go through a JSON parser's float reading, which need not be exact).
Usage: from_mcap.py RECORDING [SOURCE TEXT]"""
import json
import sys

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory


def main():
    frames, truth = {}, {}
    with open(sys.argv[1], "rb") as f:
        for _schema, channel, _message, msg in make_reader(
            f, decoder_factories=[DecoderFactory()]
        ).iter_decoded_messages():
            if channel.topic == "/epuck/sensors":
                frames[msg.seq] = {
                    "seq": msg.seq,
                    "stamp_ns": msg.stamp_ns,
                    "proximity": [repr(float(v)) for v in msg.proximity],
                    "wheel_speed": [repr(float(v)) for v in msg.wheel_speed],
                }
            elif channel.topic == "/epuck/truth":
                truth[msg.seq] = {"x": repr(msg.x), "y": repr(msg.y), "location": msg.location}
    out = [dict(frames[s], **truth[s]) for s in sorted(frames)]
    source = sys.argv[2] if len(sys.argv) > 2 else sys.argv[1]
    json.dump({"source": source, "frames": out}, sys.stdout, indent=None)
    print()


if __name__ == "__main__":
    main()
