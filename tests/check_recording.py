#!/usr/bin/env python3
"""Checks a recording with the independent readers a user would open it with.

    check_recording.py FILE --frames N

- mcap + mcap-ros2-support: every message decodes with the embedded ros2msg schema, and the
  decoded sensor and truth streams hold seq 0..N-1 with matching stamps;
- rosbags (AnyReader, ROS 2 typesystem): every message deserialises;
- pymcap-cli doctor: the file passes its structural checks.
Exits non-zero, naming what failed.
"""
import argparse
import math
import subprocess
import sys
from pathlib import Path

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore


def fail(msg):
    print(f"check_recording: FAIL: {msg}")
    sys.exit(1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("file", type=Path)
    ap.add_argument("--frames", type=int, required=True)
    a = ap.parse_args()

    seqs = {"/epuck/sensors": [], "/epuck/truth": []}
    stamps = {"/epuck/sensors": [], "/epuck/truth": []}
    with open(a.file, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        if header.profile != "ros2":
            fail(f"profile is {header.profile!r}, expected 'ros2'")
        n = 0
        for schema, channel, message, msg in reader.iter_decoded_messages():
            n += 1
            if schema.encoding != "ros2msg" or channel.message_encoding != "cdr":
                fail(f"{channel.topic}: {schema.encoding}/{channel.message_encoding}")
            if "offered_qos_profiles" not in channel.metadata:
                fail(f"{channel.topic}: no offered_qos_profiles in channel metadata")
            if channel.topic in seqs:
                seqs[channel.topic].append(msg.seq)
                stamps[channel.topic].append(msg.stamp_ns)
                if message.log_time != msg.stamp_ns:
                    fail(f"{channel.topic} seq {msg.seq}: log_time {message.log_time} != stamp {msg.stamp_ns}")
            if channel.topic == "/epuck/sensors":
                if len(msg.proximity) != 8 or not all(0.0 <= p <= 1.0 for p in msg.proximity):
                    fail(f"sensors seq {msg.seq}: proximity {msg.proximity}")
                if not all(math.isfinite(w) and abs(w) <= 6.5 for w in msg.wheel_speed):
                    fail(f"sensors seq {msg.seq}: wheel speed {msg.wheel_speed}")
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    for topic, s in seqs.items():
        if s != list(range(a.frames)):
            fail(f"{topic}: {len(s)} messages, expected seq 0..{a.frames - 1} without gaps")
    if stamps["/epuck/sensors"] != stamps["/epuck/truth"]:
        fail("sensor and truth stamps differ")
    for key in ("world", "seed", "sensor_range_m", "noise", "frame_period_ns"):
        if key not in meta.get("run", {}):
            fail(f"run metadata lacks {key!r}: {meta.get('run')}")
    print(f"mcap + mcap_ros2: decoded {n} messages; run metadata {meta['run']}")

    typestore = get_typestore(Stores.LATEST)
    with AnyReader([a.file], default_typestore=typestore) as r:
        types = ", ".join(sorted({c.msgtype for c in r.connections}))
        m = 0
        for conn, _t, raw in r.messages():
            r.deserialize(raw, conn.msgtype)
            m += 1
    if m != n:
        fail(f"rosbags read {m} messages, mcap read {n}")
    print(f"rosbags: deserialised {m} messages ({types})")

    doctor = subprocess.run(["pymcap-cli", "doctor", str(a.file)], capture_output=True, text=True)
    if doctor.returncode != 0:
        print(doctor.stdout, doctor.stderr)
        fail("pymcap-cli doctor failed")
    last = [l for l in doctor.stdout.splitlines() if l.strip()][-2:]
    print("pymcap-cli doctor: " + " ".join(l.strip() for l in last))


if __name__ == "__main__":
    main()
