#!/usr/bin/env python3
"""Checks a recording with the independent readers a user would open it with.

    check_recording.py FILE --frames N
    check_recording.py FILE --crash-cut     # a file whose recorder was killed

A crash-cut file has no summary and no footer: mcap's StreamReader reads every record up to the
cut and then raises EndOfFile; `pymcap-cli recover FILE COPY` writes a complete copy. With
--crash-cut the streaming read must give seq 0..k-1 without gaps, and the recovered copy must
pass every check below with k frames.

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


def recover(path):
    """Streams a crash-cut file up to its cut, then recovers a complete copy."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader
    from mcap.exceptions import EndOfFile

    channels, seqs = {}, []
    try:
        with open(path, "rb") as f:
            for rec in StreamReader(f).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message) and channels.get(rec.channel_id) == "/epuck/sensors":
                    seqs.append(rec.sequence)
        fail(f"{path}: read to its end: not crash-cut (a footer was found)")
    except EndOfFile:
        pass
    k = len(seqs)
    if k == 0 or seqs != list(range(k)):
        fail(f"{path}: streamed {k} sensor frames up to the cut, expected seq 0..{k - 1}")
    copy = Path(str(path) + ".recovered.mcap")
    r = subprocess.run(["pymcap-cli", "recover", str(path), str(copy)], capture_output=True, text=True)
    if r.returncode not in (0, 3) or not copy.exists():
        fail(f"pymcap-cli recover {path}: exit {r.returncode}\n{r.stdout}{r.stderr}")
    print(f"crash-cut: streamed {k} sensor frames up to the cut; recovered a complete copy {copy}")
    return copy, k


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("file", type=Path)
    ap.add_argument("--frames", type=int)
    ap.add_argument("--crash-cut", action="store_true")
    a = ap.parse_args()
    if a.crash_cut:
        a.file, a.frames = recover(a.file)
    elif a.frames is None:
        fail("--frames N or --crash-cut is needed")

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
