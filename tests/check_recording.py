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
- the world it carries: the `world/` attachments (its metadata .toml first, its MJCF), one
  /world/scene SceneUpdate (foxglove_msgs, decoded by mcap_ros2 and rosbags from the embedded
  schema) with a label for every point and room of the attached metadata, and a /world/robot
  update at every truth frame's stamp, placed where the truth says;
- a world with moving bodies (obstacles, blinkers, targets): /echoloc/bodies at every frame
  (seq 0..N-1, the frames' stamps, one entry per moving body of the attached metadata), each
  moving obstacle on the path the metadata gives it, and /world/bodies drawings that never lag
  the bodies by 2 mm or more (one shape per body there, where the last drawing put it);
- pymcap-cli doctor: the file passes its structural checks.
Exits non-zero, naming what failed.
"""
import argparse
import json
import math
import struct
import tomllib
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
                elif isinstance(rec, Message) and channels.get(rec.channel_id) == "/echoloc/sensors":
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


def check_world(meta, attachments, scenes, robots, truths):
    w = meta.get("world")
    if w is None or w.get("embedded") != "true":
        fail(f"the recording carries no world: world metadata {w}")
    files = w["files"].split(",")
    if files[0] != w["metadata_file"] or not all(f in attachments for f in files):
        fail(f"world files {files}, attachments {sorted(attachments)}")
    world = tomllib.loads(attachments[files[0]].decode())
    if f"world/{world['mjcf']}" not in attachments:
        fail(f"the MJCF {world['mjcf']} is not attached")
    if len(scenes) != 1:
        fail(f"{len(scenes)} /world/scene messages, expected 1")
    ents = {e.id: e for e in scenes[0].entities}
    for e in ("world/geoms", "world/points", "world/rooms"):
        if e not in ents or ents[e].frame_id != "world":
            fail(f"/world/scene lacks entity {e} in frame 'world': {sorted(ents)}")
    if len(ents["world/geoms"].cubes) < 4:
        fail(f"/world/scene: {len(ents['world/geoms'].cubes)} boxes, expected the walls")
    labels = [t.text for t in ents["world/points"].texts]
    if labels != [p["name"] for p in world["point"]]:
        fail(f"point labels {labels} are not the attached world's points")
    rooms = [t.text for t in ents["world/rooms"].texts]
    if rooms != [r["name"] for r in world.get("room", [])]:
        fail(f"room labels {rooms} are not the attached world's rooms")
    for t in truths:
        r = robots.get(t.stamp_ns)
        if r is None:
            fail(f"no /world/robot update at truth seq {t.seq}")
        p = r.entities[0].cylinders[0].pose.position
        if abs(p.x - t.x) > 1e-12 or abs(p.y - t.y) > 1e-12:
            fail(f"robot drawn at ({p.x}, {p.y}), truth seq {t.seq} at ({t.x}, {t.y})")
    print(f"world: '{w['name']}' carried ({', '.join(files)}); scene of "
          f"{len(ents['world/geoms'].cubes)} boxes, {len(labels)} points, {len(rooms)} rooms; "
          f"the robot drawn at all {len(truths)} truth frames")


def on_path(p, path, closed):
    """Distance from point p to the polyline path (closed: back to its start), m."""
    pts = path + ([path[0]] if closed else [])
    best = math.inf
    for (ax, ay), (bx, by) in zip(pts, pts[1:]):
        dx, dy = bx - ax, by - ay
        L = dx * dx + dy * dy
        t = 0.0 if L == 0 else max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - ay) * dy) / L))
        best = min(best, math.hypot(p[0] - ax - t * dx, p[1] - ay - t * dy))
    return best


def check_bodies(world, bodies, drawings, frames):
    """The moving bodies: every frame's poses, the obstacles on their paths, and a drawing
    that keeps up with them (REDRAW_MOVE_M = 2 mm in echoloc_scene::bodies)."""
    names = ([o["body"] for o in world.get("obstacle", [])]
             + [b["body"] for b in world.get("blinker", [])]
             + [t["body"] for t in world.get("target", [])])
    if not names:
        if bodies or drawings:
            fail(f"{len(bodies)} /echoloc/bodies and {len(drawings)} /world/bodies messages "
                 "in a world without moving bodies")
        return
    if [b.seq for b in bodies] != list(range(frames)):
        fail(f"/echoloc/bodies: {len(bodies)} messages, expected seq 0..{frames - 1}")
    for b in bodies:
        if b.count != len(names):
            fail(f"/echoloc/bodies seq {b.seq}: count {b.count}, the world has {len(names)} ({names})")
        for i, o in enumerate(world.get("obstacle", [])):
            d = on_path((b.x[i], b.y[i]), o["path"], not o.get("back-and-forth", False))
            if d > 1e-6 or not b.present[i]:
                fail(f"/echoloc/bodies seq {b.seq}: obstacle {o['body']} at ({b.x[i]}, {b.y[i]}), "
                     f"{d} m off its path (present {b.present[i]})")
    if not drawings:
        fail("no /world/bodies drawing of the moving bodies")
    times = sorted(drawings)
    k, drawn = 0, None
    for b in bodies:
        while k < len(times) and times[k] <= b.stamp_ns:
            drawn = drawings[times[k]]
            k += 1
        if drawn is None:
            fail(f"/echoloc/bodies seq {b.seq}: nothing drawn yet")
        e = drawn.entities[0]
        shapes = [c.pose.position for c in list(e.cylinders) + list(e.cubes) + list(e.spheres)]
        there = [i for i in range(len(names)) if b.present[i]]
        if len(shapes) != len(there):
            fail(f"/echoloc/bodies seq {b.seq}: {len(there)} bodies there, {len(shapes)} drawn")
        # Each body there has its own shape drawn within 2 mm of it: the drawing lists boxes,
        # cylinders and spheres apart, so each body takes the nearest shape no other has taken
        # (a body missing under another's shape leaves one shape short).
        free = list(range(len(shapes)))
        for i in there:
            j = min(free, key=lambda j: math.hypot(shapes[j].x - b.x[i], shapes[j].y - b.y[i]))
            free.remove(j)
            lag = math.hypot(shapes[j].x - b.x[i], shapes[j].y - b.y[i])
            if lag >= 0.002 + 1e-6:
                fail(f"/echoloc/bodies seq {b.seq}: {names[i]} drawn {lag * 1000:.2f} mm "
                     "from where it is")
    print(f"bodies: {len(names)} moving bodies at all {len(bodies)} frames, obstacles on their "
          f"paths; {len(drawings)} drawings, none 2 mm behind")


def check_frames(meta, frames):
    """Every sensor frame has the layout of the robot the `robot` metadata record describes,
    and its values are in the ranges the description gives."""
    if "robot" not in meta or "json" not in meta["robot"]:
        fail(f"no robot metadata record with a 'json' key: {sorted(meta)}")
    robot = json.loads(meta["robot"]["json"])
    ranges, actuators = robot["ranges"], robot.get("actuators", [])
    names = [r["name"] for r in ranges] + [a["name"] for a in actuators]
    if len(set(names)) != len(names):
        fail(f"robot value names repeat: {names}")
    for f in frames:
        if (f.num_ranges, f.num_actuators) != (len(ranges), len(actuators)):
            fail(f"sensors seq {f.seq}: {f.num_ranges} ranges and {f.num_actuators} actuators, "
                 f"robot {robot['name']} has {len(ranges)} and {len(actuators)}")
        values = list(f.value)
        if any(v != 0.0 for v in values[len(names):]):
            fail(f"sensors seq {f.seq}: values beyond the robot's {len(names)} are not 0")
        for r, v in zip(ranges, values):
            top = 1.0 if r["reads"] == "proximity" else r["range_m"]
            # The wire holds f32: the range itself may come back one f32 step above it.
            top32 = struct.unpack("<f", struct.pack("<f", top))[0]
            if not (0.0 <= v <= max(top, top32)):
                fail(f"sensors seq {f.seq}: {r['name']} = {v}, expected 0..{top} ({r['reads']})")
        for a, v in zip(actuators, values[len(ranges):]):
            slack = 0.05 * (a["max"] - a["min"])  # a measured speed overshoots a little
            if not (math.isfinite(v) and a["min"] - slack <= v <= a["max"] + slack):
                fail(f"sensors seq {f.seq}: {a['name']} = {v} {a['unit']}, "
                     f"expected {a['min']}..{a['max']}")
    print(f"robot {robot['name']}: {len(frames)} frames of {len(names)} values "
          f"({', '.join(names)})")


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

    seqs = {"/echoloc/sensors": [], "/echoloc/truth": []}
    stamps = {"/echoloc/sensors": [], "/echoloc/truth": []}
    with open(a.file, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        if header.profile != "ros2":
            fail(f"profile is {header.profile!r}, expected 'ros2'")
        n = 0
        scenes, robots, truths, frames, bodies, drawings = [], {}, [], [], [], {}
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
            if channel.topic == "/world/scene":
                scenes.append(msg)
            if channel.topic == "/world/robot":
                robots[message.log_time] = msg
            if channel.topic == "/echoloc/truth":
                truths.append(msg)
            if channel.topic == "/echoloc/sensors":
                frames.append(msg)
            if channel.topic == "/echoloc/bodies":
                bodies.append(msg)
            if channel.topic == "/world/bodies":
                drawings[message.log_time] = msg
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {at.name: at.data for at in reader.iter_attachments()}
    check_world(meta, attachments, scenes, robots, truths)
    w = meta["world"]
    world = tomllib.loads(attachments[w["metadata_file"]].decode())
    # A crash-cut copy may end between a frame and what follows it.
    check_bodies(world, bodies, drawings, len(bodies) if a.crash_cut else a.frames)
    check_frames(meta, frames)
    for topic, s in seqs.items():
        # A crash may cut between a frame and its truth (they share a log time, and a chunk
        # can end between them): the truth may then end one frame short of the frames.
        short = a.crash_cut and topic == "/echoloc/truth" and s == list(range(a.frames - 1))
        if s != list(range(a.frames)) and not short:
            fail(f"{topic}: {len(s)} messages, expected seq 0..{a.frames - 1} without gaps")
    common = len(stamps["/echoloc/truth"])
    if stamps["/echoloc/sensors"][:common] != stamps["/echoloc/truth"]:
        fail("sensor and truth stamps differ")
    for key in ("world", "seed", "robot", "noise", "frame_period_ns"):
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
