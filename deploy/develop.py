#!/usr/bin/env python3
"""The development search behind the reproduction's "beyond the paper" rows.

Every candidate setting is cross-validated by `trainer train` (the one protocol) on each
development recording (seeds other than the reproduction's test seeds), and the candidate with
the best mean test performance over them is the task's choice. The test recordings of
`deploy/reproduce` are never read here, so the rows it reports with these choices are held out.

  develop.py --bin target/release --out docs/development.md --json docs/results/development.json \
      --reservoirs 5 --events p1-s1.mcap,p1-s3.mcap ... --localisation p2-s1.mcap,p2-s3.mcap ...

Run through deploy/develop, which makes the recordings.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

# (task, candidate name, trainer flags). The first of each task is the paper's setting (Tables 2
# and 4), the baseline the others are measured against. The "one leak rate" candidates keep a
# single pool (one α for every neuron); the paper's "no" row is α = 1.
CANDIDATES = [
    ("events", "paper: α = 0.8", []),
    ("events", "3 pools α = 0.05, 0.8, 1", ["--leak-rates", "0.05,0.8,1"]),
    ("events", "4 pools α = 0.02, 0.1, 0.5, 1", ["--leak-rates", "0.02,0.1,0.5,1"]),
    ("locations-one-leak", "paper: α = 1", ["--leak-rates", "1"]),
    ("locations-one-leak", "α = 0.5", ["--leak-rates", "0.5"]),
    ("locations-one-leak", "α = 0.3", ["--leak-rates", "0.3"]),
    ("locations-one-leak", "α = 0.2", ["--leak-rates", "0.2"]),
    ("locations-one-leak", "α = 0.1", ["--leak-rates", "0.1"]),
    ("locations-one-leak", "α = 0.05", ["--leak-rates", "0.05"]),
    ("locations-one-leak", "α = 1, spectral radius 0.99", ["--leak-rates", "1", "--spectral-radius", "0.99"]),
    ("locations-one-leak", "α = 0.15", ["--leak-rates", "0.15"]),
    ("locations-one-leak", "α = 0.2, spectral radius 0.99", ["--leak-rates", "0.2", "--spectral-radius", "0.99"]),
    ("locations", "paper: 3 pools α = 0.05, 0.8, 1", []),
    ("locations", "3 pools α = 0.1, 0.3, 1", ["--leak-rates", "0.1,0.3,1"]),
    ("locations", "4 pools α = 0.02, 0.1, 0.5, 1", ["--leak-rates", "0.02,0.1,0.5,1"]),
    ("locations", "4 pools α = 0.05, 0.2, 0.8, 1", ["--leak-rates", "0.05,0.2,0.8,1"]),
    ("locations", "5 pools α = 0.02, 0.05, 0.2, 0.5, 1", ["--leak-rates", "0.02,0.05,0.2,0.5,1"]),
    ("locations", "3 pools, spectral radius 0.99", ["--spectral-radius", "0.99"]),
    ("locations", "3 pools, input scaling 0.5", ["--input-scaling", "0.5"]),
    ("locations", "3 pools, d_t = 5", ["--d-t", "5"]),
    ("locations", "3 pools, d_t = 20", ["--d-t", "20"]),
    ("locations", "one pool α = 0.2", ["--leak-rates", "0.2"]),
    ("locations", "2 pools α = 0.1, 0.3", ["--leak-rates", "0.1,0.3"]),
    ("locations", "3 pools α = 0.1, 0.2, 0.3", ["--leak-rates", "0.1,0.2,0.3"]),
    ("locations", "3 pools α = 0.05, 0.2, 1", ["--leak-rates", "0.05,0.2,1"]),
    ("rooms", "paper: 3 pools α = 0.05, 0.8, 1", []),
    ("rooms", "3 pools α = 0.1, 0.3, 1", ["--leak-rates", "0.1,0.3,1"]),
    ("rooms", "4 pools α = 0.02, 0.1, 0.5, 1", ["--leak-rates", "0.02,0.1,0.5,1"]),
    ("rooms", "4 pools α = 0.05, 0.2, 0.8, 1", ["--leak-rates", "0.05,0.2,0.8,1"]),
    ("rooms", "5 pools α = 0.02, 0.05, 0.2, 0.5, 1", ["--leak-rates", "0.02,0.05,0.2,0.5,1"]),
    ("rooms", "3 pools, spectral radius 0.99", ["--spectral-radius", "0.99"]),
    ("rooms", "3 pools, input scaling 0.5", ["--input-scaling", "0.5"]),
    ("rooms", "3 pools, d_t = 10", ["--d-t", "10"]),
    ("rooms", "3 pools, d_t = 40", ["--d-t", "40"]),
    ("rooms", "one pool α = 0.2", ["--leak-rates", "0.2"]),
    ("rooms", "one pool α = 0.1", ["--leak-rates", "0.1"]),
    ("rooms", "3 pools α = 0.01, 0.1, 1", ["--leak-rates", "0.01,0.1,1"]),
    ("rooms", "4 pools α = 0.01, 0.05, 0.2, 1", ["--leak-rates", "0.01,0.05,0.2,1"]),
    ("rooms", "4 pools α = 0.05, 0.2, 0.8, 1, spectral radius 0.99",
     ["--leak-rates", "0.05,0.2,0.8,1", "--spectral-radius", "0.99"]),
    # Third round: band-pass neurons, each pool's band from β to α, fixed
    # before any band-pass result was seen. Not for the one-leak-rate row: a band-pass neuron
    # has two rates.
    ("events", "band-pass: α = 0.05, 0.8, 1, β = 0.005, 0.08, 0.1",
     ["--leak-rates", "0.05,0.8,1", "--band-rates", "0.005,0.08,0.1"]),
    ("events", "band-pass: α = 0.05, 0.8, 1, β = 0, 0.02, 0.2",
     ["--leak-rates", "0.05,0.8,1", "--band-rates", "0,0.02,0.2"]),
    ("events", "band-pass: α = 0.8, β = 0.05", ["--leak-rates", "0.8", "--band-rates", "0.05"]),
    ("locations", "band-pass: α = 0.1, 0.3, 1, β = 0.01, 0.03, 0.1",
     ["--leak-rates", "0.1,0.3,1", "--band-rates", "0.01,0.03,0.1"]),
    ("locations", "band-pass: α = 0.1, 0.2, 0.3, β = 0.01, 0.02, 0.03",
     ["--leak-rates", "0.1,0.2,0.3", "--band-rates", "0.01,0.02,0.03"]),
    ("locations", "band-pass: α = 0.1, 0.2, 0.3, 1, β = 0, 0, 0.03, 0.1",
     ["--leak-rates", "0.1,0.2,0.3,1", "--band-rates", "0,0,0.03,0.1"]),
    ("locations", "band-pass: α = 0.05, 0.2, 0.8, 1, β = 0.005, 0.02, 0.08, 0.2",
     ["--leak-rates", "0.05,0.2,0.8,1", "--band-rates", "0.005,0.02,0.08,0.2"]),
    ("rooms", "band-pass: α = 0.05, 0.2, 1, β = 0.005, 0.02, 0.1",
     ["--leak-rates", "0.05,0.2,1", "--band-rates", "0.005,0.02,0.1"]),
    ("rooms", "band-pass: α = 0.1, 0.3, 1, β = 0, 0.03, 0.1",
     ["--leak-rates", "0.1,0.3,1", "--band-rates", "0,0.03,0.1"]),
    ("rooms", "band-pass: α = 0.1, β = 0.01", ["--leak-rates", "0.1", "--band-rates", "0.01"]),
    ("rooms", "band-pass: α = 0.02, 0.1, 0.5, 1, β = 0.002, 0.01, 0.05, 0.2",
     ["--leak-rates", "0.02,0.1,0.5,1", "--band-rates", "0.002,0.01,0.05,0.2"]),
]


def train(bin_dir, row, flags, recording, reservoirs, seed):
    task = "locations" if row == "locations-one-leak" else row
    with tempfile.TemporaryDirectory() as out:
        cmd = [os.path.join(bin_dir, "trainer"), "train", "--task", task,
               "--reservoirs", str(reservoirs), "--seed", str(seed), "--out-dir", out,
               *flags, recording]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            sys.exit(f"develop: error: {' '.join(cmd)} failed:\n{done.stderr}")
        with open(os.path.join(out, f"{task}-report.json")) as f:
            report = json.load(f)
    return report["test"]["mean"], report["train"]["mean"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bin", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--json", required=True)
    ap.add_argument("--reservoirs", type=int, default=5)
    # Reservoir seeds of the search: not the reproduction's 1…30, so that no reservoir it
    # reports was seen here either.
    ap.add_argument("--seed", type=int, default=1001)
    ap.add_argument("--events", required=True, help="comma-separated p1 recordings")
    ap.add_argument("--localisation", required=True, help="comma-separated p2 recordings")
    ap.add_argument("--seeds", required=True,
                    help="comma-separated simulator seeds of the recordings (the reproduction "
                         "refuses a held-out run of one of them)")
    a = ap.parse_args()
    # Relative to the working directory (the repository root), so that the JSON reads the same
    # on every machine.
    recordings = {k: [os.path.relpath(p) for p in v.split(",")]
                  for k, v in (("events", a.events), ("localisation", a.localisation))}
    for paths in recordings.values():
        for p in paths:
            if not os.path.isfile(p):
                sys.exit(f"develop: error: recording '{p}' does not exist")
    seeds = [int(x) for x in a.seeds.split(",")]
    start = time.time()
    results = []
    for row, name, flags in CANDIDATES:
        recs = recordings["events" if row == "events" else "localisation"]
        tests, trains = [], []
        for r in recs:
            test, tr = train(a.bin, row, flags, r, a.reservoirs, a.seed)
            tests.append(test)
            trains.append(tr)
        mean = sum(tests) / len(tests)
        results.append({"row": row, "candidate": name, "flags": flags, "recordings": recs,
                        "test": tests, "train": trains, "test_mean": mean})
        print(f"  {row:20} {name:40} test {100 * mean:5.1f} %  "
              f"({', '.join(f'{100 * t:.1f}' for t in tests)})", flush=True)
    chosen = {}
    for r in results:
        best = chosen.get(r["row"])
        # Strictly better only: a tie keeps the earlier (the paper's, or the simpler) candidate.
        if best is None or r["test_mean"] > best["test_mean"]:
            chosen[r["row"]] = r
    seconds = time.time() - start
    with open(a.json, "w") as f:
        json.dump({"reservoirs": a.reservoirs, "seed": a.seed, "seeds": seeds,
                   "recordings": recordings,
                   "results": results, "chosen": {k: v["candidate"] for k, v in chosen.items()},
                   "seconds": seconds}, f, indent=1)
    lines = [
        "# Development search: the settings of the reproduction's \"beyond the paper\" rows",
        "",
        "Written by `deploy/develop`. Every candidate is cross-validated by `trainer train` (the "
        "reproduction's protocol) on each development recording below, with "
        f"{a.reservoirs} reservoirs (seeds {a.seed}…{a.seed + a.reservoirs - 1}, none of the "
        "reproduction's 1…30). The best mean test performance over the recordings is each row's "
        "choice (a tie keeps the earlier candidate). `deploy/reproduce` reports the choices on its "
        "own test recordings (other seeds), never read here. "
        f"The search took {seconds:.0f} s.",
        "",
        "The candidates were not all fixed in advance: a first round had the paper's settings, "
        "other pools, spectral radius, input scaling and d_t; after seeing it, α = 0.15 and "
        "α = 0.2 with spectral radius 0.99 (one leak rate), one and two pools and slower pools "
        "(locations and rooms) were added. A third round added band-pass neurons (each pool's "
        "neurons with a second low-pass stage of rate β, keeping the band between β and α), "
        "written before any band-pass result was seen. That is what development recordings are "
        "for, but it makes a chosen row's mean here optimistic: the held-out rows of the reproduction are "
        "the figures to quote. Means are over recordings of each recording's mean over the "
        "reservoirs; a difference of a few hundredths of a point is within the noise.",
        "",
        "Development recordings: " + ", ".join(f"`{os.path.basename(p)}`" for p in
                                               recordings["events"] + recordings["localisation"])
        + f" (seeds {', '.join(map(str, seeds))}).",
        "",
    ]
    for row in dict.fromkeys(r["row"] for r in results):
        rows = [r for r in results if r["row"] == row]
        names = [os.path.basename(p).removesuffix(".mcap") for p in rows[0]["recordings"]]
        lines += [f"## {row}", "", "| candidate | " + " | ".join(names) + " | mean | |",
                  "|---|" + "---|" * (len(names) + 2)]
        for r in rows:
            mark = "**chosen**" if chosen[row] is r else ""
            lines.append(f"| {r['candidate']} | " + " | ".join(f"{100 * t:.2f} %" for t in r["test"])
                         + f" | {100 * r['test_mean']:.2f} % | {mark} |")
        lines.append("")
    with open(a.out, "w") as f:
        f.write("\n".join(lines))
    print(f"develop: wrote {a.out} and {a.json} ({seconds:.0f} s)")


if __name__ == "__main__":
    main()
