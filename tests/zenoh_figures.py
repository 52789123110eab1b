#!/usr/bin/env python3
"""An independent Zenoh client (eclipse-zenoh, not echoloc's code) of a run's figures: the
accuracy and health a predictions' exporter puts beside the predictions.

    python3 tests/zenoh_figures.py ENDPOINT ROBOT TASK PREDICTIONS FRAMES SECONDS

Connects as a peer to ENDPOINT (multicast scouting off), subscribes to
`echoloc/ROBOT/accuracy/*` and `echoloc/ROBOT/health`, prints "ready" (on stderr), and waits
until a put on `echoloc/ROBOT/accuracy/TASK` counts at least PREDICTIONS predictions and
FRAMES raw frames (scored and unscored), with a health put seen. Then it asks for both keys
with a Zenoh `get` and prints one JSON line per document: {"via": "put" or "get", "key": …,
"doc": …} (the newest put of each key, then each reply). Exits 0 then, 1 if SECONDS pass first
or a payload is not JSON of version 1.

    python3 tests/zenoh_figures.py ENDPOINT ROBOT --count-health SECONDS

counts the health puts that arrive within SECONDS once the peer is there (after "ready") and
prints {"health_puts": N, "newest": the last one}.
"""
import json
import sys
import time

import zenoh


def parse(sample):
    doc = json.loads(sample.payload.to_bytes())
    if doc.get("version") != 1:
        raise ValueError(f"{sample.key_expr}: version {doc.get('version')}, expected 1")
    return str(sample.key_expr), doc


def open_session(endpoint, seconds):
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("listen/endpoints", "[]")
    session = zenoh.open(conf)
    deadline = time.time() + seconds
    while not list(session.info.peers_zid()):
        if time.time() > deadline:
            return None
        time.sleep(0.02)
    return session


def count_health(endpoint, robot, seconds):
    session = open_session(endpoint, 30)
    if session is None:
        print(f"no peer on {endpoint} within 30 s", file=sys.stderr)
        return 1
    sub = session.declare_subscriber(f"echoloc/{robot}/health")
    print("ready", file=sys.stderr, flush=True)
    count, newest, end = 0, None, time.time() + seconds
    while time.time() < end:
        sample = sub.try_recv()
        if sample is None:
            time.sleep(0.005)
            continue
        newest = parse(sample)[1]
        count += 1
    print(json.dumps({"health_puts": count, "newest": newest}), flush=True)
    session.close()
    return 0


def main():
    if len(sys.argv) == 5 and sys.argv[3] == "--count-health":
        return count_health(sys.argv[1], sys.argv[2], float(sys.argv[4]))
    endpoint, robot, task = sys.argv[1], sys.argv[2], sys.argv[3]
    predictions, frames, seconds = int(sys.argv[4]), int(sys.argv[5]), float(sys.argv[6])
    deadline = time.time() + seconds
    session = open_session(endpoint, seconds)
    if session is None:
        print(f"no peer on {endpoint} within {seconds} s", file=sys.stderr)
        return 1
    subs = [session.declare_subscriber(f"echoloc/{robot}/accuracy/*"),
            session.declare_subscriber(f"echoloc/{robot}/health")]
    print("ready", file=sys.stderr, flush=True)
    newest = {}
    wanted = f"echoloc/{robot}/accuracy/{task}"
    health = f"echoloc/{robot}/health"

    def done():
        a = newest.get(wanted)
        return (a is not None and health in newest and a["predictions"] >= predictions
                and a["scored"] + a["unscored"] >= frames)

    while not done():
        if time.time() > deadline:
            print(f"within {seconds} s, the newest figures were {json.dumps(newest)}",
                  file=sys.stderr)
            return 1
        got = False
        for sub in subs:
            sample = sub.try_recv()
            if sample is not None:
                key, doc = parse(sample)
                newest[key] = doc
                got = True
        if not got:
            time.sleep(0.005)
    for key, doc in newest.items():
        print(json.dumps({"via": "put", "key": key, "doc": doc}), flush=True)
    for selector in (f"echoloc/{robot}/accuracy/*", health):
        for reply in session.get(selector, timeout=10.0):
            if reply.ok is None:
                print(f"{selector}: an error reply", file=sys.stderr)
                return 1
            key, doc = parse(reply.ok)
            print(json.dumps({"via": "get", "key": key, "doc": doc}), flush=True)
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
