"""An independent Foxglove WebSocket client (the `websockets` package, the protocol from its
spec): connects to echoloc's `viz`, checks what it advertises, subscribes to everything for a
while and prints, as JSON, what it received (for tests/tests/viz.rs to judge).

usage: viz_client.py URL SECONDS [--stall] [--robots ID,ID...]
  --stall: subscribe to everything, then read nothing for SECONDS (a client that stalls).
  --robots: a fleet's viz: each robot's topics are expected under /ID/, and the frame
            transforms on /tf.

The moving bodies (/echoloc/bodies and their drawing /world/bodies) are decoded with
mcap-ros2-support's decoder from the schema viz advertises, and reported under "bodies" and
"drawn".
"""
import asyncio
import json
import struct
import sys
import time

import websockets
from mcap_ros2._dynamic import generate_dynamic

WANT = {
    "/echoloc/sensors": "echoloc_msgs/msg/SensorFrame",
    "/echoloc/truth": "echoloc_msgs/msg/Truth",
    "/echoloc/prediction/locations": "echoloc_msgs/msg/Prediction",
    "/world/scene": "foxglove_msgs/msg/SceneUpdate",
    "/world/robot": "foxglove_msgs/msg/SceneUpdate",
    "/world/prediction": "foxglove_msgs/msg/SceneUpdate",
}


async def stall(url, seconds):
    """Subscribes to every channel, then reads nothing: the server's queue for it fills."""
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None,
                                  max_queue=1, ping_interval=None) as ws:
        loop = asyncio.get_running_loop()
        end = loop.time() + 2
        subscribed = 0
        while loop.time() < end:
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=0.2)
            except asyncio.TimeoutError:
                continue
            if isinstance(msg, str):
                j = json.loads(msg)
                if j.get("op") == "advertise":
                    subs = [{"id": 1000 + c["id"], "channelId": c["id"]} for c in j["channels"]]
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    subscribed += len(subs)
        # The transport stops reading: nothing is taken off the socket from here on.
        ws.transport.pause_reading()
        await asyncio.sleep(seconds)
        print(json.dumps({"subscribed": subscribed}))


async def main(url, seconds, robots):
    out = {"subprotocol": None, "channels": {}, "counts": {}, "sensors": [], "texts": {},
           "json": {}, "frames": {}, "bodies": [], "drawn": []}
    decoders = {}
    # Per topic: received (wall, ns) minus the message's log time, which viz sets as it takes
    # the message off the bus; for sensor frames stamped in Unix time (hardware), received
    # minus the sensing stamp too.
    from_viz, from_sensing = {}, []
    # A client must offer foxglove.sdk.v1: the server refuses the old name alone.
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
        out["subprotocol"] = ws.subprotocol
        channels = {}
        subscribed = {}
        loop = asyncio.get_running_loop()
        end = loop.time() + seconds
        while loop.time() < end:
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=max(0.1, end - loop.time()))
            except asyncio.TimeoutError:
                break
            if isinstance(msg, str):
                j = json.loads(msg)
                if j.get("op") == "advertise":
                    new = []
                    for c in j["channels"]:
                        channels[c["id"]] = c
                        out["channels"][c["topic"]] = {
                            k: c.get(k) for k in ("encoding", "schemaName", "schemaEncoding")
                        }
                        if c["id"] not in subscribed.values():
                            sid = len(subscribed) + 1
                            subscribed[sid] = c["id"]
                            new.append({"id": sid, "channelId": c["id"]})
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            if msg[0] != 1:  # message data
                continue
            received = time.time_ns()
            sid, log_time = struct.unpack_from("<IQ", msg, 1)
            data = msg[13:]
            topic = channels[subscribed[sid]]["topic"]
            from_viz.setdefault(topic, []).append(received - log_time)
            if topic == "/echoloc/sensors":
                stamp = struct.unpack_from("<Q", data, 12)[0]
                if stamp > 10**18:
                    from_sensing.append(received - stamp)
            out["counts"][topic] = out["counts"].get(topic, 0) + 1
            # Sensor frames: the run's own (/echoloc/sensors), or a fleet robot's
            # (/ID/echoloc/sensors), in "frames" by topic.
            kept = out["frames"].setdefault(topic, []) if topic.endswith("/echoloc/sensors") else None
            if kept is not None and len(kept) < 50:
                # CDR: 4-byte header, then the fields in order (little endian).
                assert data[:4] == b"\x00\x01\x00\x00", data[:4]
                seq, stamp, n_ranges, n_actuators = struct.unpack_from("<QQII", data, 4)
                values = struct.unpack_from("<36f", data, 28)
                kept.append({"seq": seq, "stamp_ns": stamp, "hex": data.hex(),
                             "ranges": values[:n_ranges],
                             "actuators": values[n_ranges:n_ranges + n_actuators]})
            if channels[subscribed[sid]].get("encoding") == "json":
                kept = out["json"].setdefault(topic, [])
                if len(kept) < 50:
                    kept.append(json.loads(data))
            if topic.endswith("/echoloc/bodies") or topic.endswith("/world/bodies"):
                c = channels[subscribed[sid]]
                if c["id"] not in decoders:
                    decoders[c["id"]] = generate_dynamic(c["schemaName"], c["schema"])[c["schemaName"]]
                m = decoders[c["id"]](data)
                if topic.endswith("/echoloc/bodies") and len(out["bodies"]) < 5000:
                    n = m.count
                    out["bodies"].append({"seq": m.seq, "x": list(m.x[:n]), "y": list(m.y[:n]),
                                          "present": list(m.present[:n])})
                elif topic.endswith("/world/bodies") and len(out["drawn"]) < 500:
                    e = m.entities[0]
                    out["drawn"].append({
                        "id": e.id,
                        "shapes": [[s.pose.position.x, s.pose.position.y]
                                   for s in list(e.cylinders) + list(e.cubes)]})
            if "/world/" in topic or topic == "/tf":
                # The printable strings of a SceneUpdate: entity ids, names, labels.
                text = "".join(chr(b) if 32 <= b < 127 else "\n" for b in data)
                words = [w for w in text.split("\n") if len(w) >= 3]
                seen = out["texts"].setdefault(topic, [])
                for w in words:
                    if w not in seen and len(seen) < 400:
                        seen.append(w)
    out["sensors"] = out["frames"].get("/echoloc/sensors", [])
    want = dict(WANT)
    if robots:
        want = {f"/{r}{t}": s for r in robots for t, s in WANT.items()}
        want["/tf"] = "foxglove.FrameTransforms"
    missing = {t: s for t, s in want.items() if out["channels"].get(t, {}).get("schemaName") != s}
    out["missing"] = missing
    out["latency_ms"] = {t: stats(v) for t, v in from_viz.items()}
    out["sensed_to_client_ms"] = stats(from_sensing)
    print(json.dumps(out))


def stats(ns):
    """p50, p99 and max of latencies in ns, as ms (None if there are none)."""
    if not ns:
        return None
    v = sorted(ns)
    at = lambda q: v[min(len(v) - 1, int(q * len(v)))] / 1e6
    return {"n": len(v), "p50": at(0.5), "p99": at(0.99), "max": v[-1] / 1e6}


if __name__ == "__main__":
    rest = sys.argv[3:]
    if "--stall" in rest:
        asyncio.run(stall(sys.argv[1], float(sys.argv[2])))
    else:
        robots = rest[rest.index("--robots") + 1].split(",") if "--robots" in rest else []
        asyncio.run(main(sys.argv[1], float(sys.argv[2]), robots))
