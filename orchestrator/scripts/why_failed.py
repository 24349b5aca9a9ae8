#!/usr/bin/env python3
"""How the failed episodes of cel runs end: for each failed episode, over its last N frames (600,
the loss limit), whether the memory's lead was mostly absent (an empty map: nothing in view to
track), mostly near the target's block (within 2.5 blocks, the target in the image) or mostly
away from it (a look-alike or a false peak held). Reads the run directories' trajectory.csv and
decisions.csv (cel run and cel eval write both), standard library only.

    python3 orchestrator/scripts/why_failed.py RUN_DIR [RUN_DIR ...] [--last 600]

Used for docs/results.md and issue 13's note of 2026-12-17 (CEL(Rules), the paper set: of 104
failed episodes 53 end with no lead, 50 with the lead away from the target).
"""
import argparse
import collections
import csv
import os


def classify(last, decisions, episode):
    counts = collections.Counter()
    for r in last:
        d = decisions.get((episode, r["frame"]))
        if not d or not d["lead_value"]:
            counts["no lead"] += 1
            continue
        col, row = float(d["lead_col"]), float(d["lead_row"])
        bx, by = int(r["block_x"]), int(r["block_y"])
        near = int(r["in_image"]) == 1 and abs(col - (bx + 0.5)) <= 2.5 and abs(row - (by + 0.5)) <= 2.5
        counts["lead near the target" if near else "lead away from the target"] += 1
    return max(counts, key=counts.get) if counts else "no frames"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dirs", nargs="+")
    ap.add_argument("--last", type=int, default=600)
    a = ap.parse_args()
    total = collections.Counter()
    for d in a.run_dirs:
        tp, dp = os.path.join(d, "trajectory.csv"), os.path.join(d, "decisions.csv")
        if not (os.path.exists(tp) and os.path.exists(dp)):
            print(f"{d}: no trajectory.csv / decisions.csv, skipped")
            continue
        rows = list(csv.DictReader(open(tp)))
        decisions = {(r["episode"], r["frame"]): r for r in csv.DictReader(open(dp))}
        episodes = collections.defaultdict(list)
        for r in rows:
            episodes[r["episode"]].append(r)
        for e, rs in episodes.items():
            if rs[-1]["status"] == "1":  # success
                total["success"] += 1
                continue
            total["failed"] += 1
            total["failed: " + classify(rs[-a.last:], decisions, e)] += 1
    for k, v in sorted(total.items()):
        print(f"{k}: {v}")


if __name__ == "__main__":
    main()
