#!/usr/bin/env python3
"""Where cognition's search beliefs hold their mass, against where the target truly is.

Reads the belief dump the cognition stage writes when CEL_BELIEF_DUMP names a directory
(every particle of the watch's and the gate's belief, every frame; docs/cognition.md,
"Looking at the beliefs") and the run directories' trajectory.csv (truth). For each belief,
each kind of episode (success / failure) and each state of the target on the frame (hidden
by an obstacle, in the open in the image, in the open out of the image), it prints the mean
mass within RADIUS metres of the target, the median distance from the target to its nearest
particle, and the mean mass the belief's own model puts out of the image, in the open in
it, and hidden in it.

    CEL_BELIEF_DUMP=/tmp/bd cel eval --pipeline orchestrator/pipelines/cel-rules.toml \\
        --scenario scenarios/training-6.toml --episodes 10 --out /tmp/ev
    orchestrator/scripts/belief_near_target.py /tmp/bd /tmp/ev/*/
"""

import argparse
import collections
import csv
import glob
import json
import math
import os
import statistics
import sys


def load_truth(run_dirs):
    """(run_id, episode, frame) -> (x, y, state), and (run_id, episode) -> success."""
    truth, success = {}, {}
    for d in run_dirs:
        summary = os.path.join(d, "summary.json")
        if not os.path.exists(summary):
            sys.exit(f"{d}: no summary.json (not a run directory)")
        with open(summary) as f:
            s = json.load(f)
        run_id = str(s["run_id"])
        for e in s["episode_results"]:
            success[(run_id, int(e["episode"]))] = bool(e["success"])
        with open(os.path.join(d, "trajectory.csv")) as f:
            for r in csv.DictReader(f):
                if r["occluder"] != "-1" and r["in_image"] == "1":
                    state = "hidden"
                elif r["in_image"] == "1":
                    state = "in image"
                else:
                    state = "out of image"
                truth[(run_id, int(r["episode"]), int(r["frame"]))] = (
                    float(r["target_x"]),
                    float(r["target_y"]),
                    state,
                )
    return truth, success


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dump", help="the directory CEL_BELIEF_DUMP named")
    ap.add_argument("runs", nargs="+", help="run directories of the same runs")
    ap.add_argument("--radius", type=float, default=5.0, help="metres (default 5)")
    a = ap.parse_args()
    truth, success = load_truth(a.runs)
    files = sorted(glob.glob(os.path.join(a.dump, "beliefs-*.csv")))
    if not files:
        sys.exit(f"{a.dump}: no beliefs-*.csv")
    # (belief, success, state) -> lists of per-frame figures
    near = collections.defaultdict(list)
    nearest = collections.defaultdict(list)
    classes = collections.defaultdict(lambda: collections.Counter())
    frames = collections.Counter()
    unmatched = 0
    for path in files:
        frame_key, acc = None, None

        def flush():
            if frame_key is None:
                return
            (run_id, ep, fr, belief) = frame_key
            t = truth.get((run_id, ep, fr))
            ok = success.get((run_id, ep))
            if t is None or ok is None:
                return
            key = (belief, ok, t[2])
            near[key].append(acc["near"])
            nearest[key].append(acc["nearest"])
            for c, m in acc["class"].items():
                classes[key][c] += m
            frames[key] += 1

        with open(path) as f:
            for r in csv.DictReader(f):
                k = (r["run_id"], int(r["episode"]), int(r["frame"]), r["belief"])
                if k != frame_key:
                    flush()
                    frame_key = k
                    acc = {"near": 0.0, "nearest": math.inf, "class": collections.Counter()}
                    if (k[0], k[1], k[2]) not in truth:
                        unmatched += 1
                t = truth.get((k[0], k[1], k[2]))
                x, y, w = float(r["x"]), float(r["y"]), float(r["w"])
                acc["class"][r["class"]] += w
                if t is not None:
                    d = math.hypot(x - t[0], y - t[1])
                    acc["nearest"] = min(acc["nearest"], d)
                    if d <= a.radius:
                        acc["near"] += w
            flush()
    print(
        f"| belief | episodes | target | frames | mass within {a.radius:g} m | nearest particle (median) "
        "| out of the image | open in it | hidden in it |"
    )
    print("|---|---|---|---:|---:|---:|---:|---:|---:|")
    for key in sorted(frames):
        belief, ok, state = key
        n = frames[key]
        c = classes[key]
        print(
            f"| {belief} | {'successes' if ok else 'failures'} | {state} | {n} "
            f"| {statistics.mean(near[key]):.3f} | {statistics.median(nearest[key]):.1f} m "
            f"| {c['out'] / n:.2f} | {c['open'] / n:.2f} | {c['hidden'] / n:.2f} |"
        )
    if unmatched:
        print(f"{unmatched} belief frames had no truth frame in the runs given", file=sys.stderr)


if __name__ == "__main__":
    main()
