#!/usr/bin/env python3
"""How the failed episodes of cel runs end: for each failed episode, over its last N frames (600,
the loss limit), whether the memory's lead was mostly absent (an empty map: nothing in view to
track), mostly near the target's block (within 2.5 blocks, the target in the image) or mostly
away from it (a look-alike or a false peak held). Reads the run directories' trajectory.csv and
decisions.csv (cel run and cel eval write both), standard library only.

    python3 orchestrator/scripts/why_failed.py RUN_DIR [RUN_DIR ...] [--last 600]
    python3 orchestrator/scripts/why_failed.py RUN_DIR ... --lead-values

With --lead-values it prints instead, by the UAV's altitude, the percentiles of the memory's
lead value (decisions.csv `lead_value`) in the frames where the lead is on the target (within
1.5 blocks of its block, the target at least half visible) and in those where it is elsewhere.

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


def lead_values(run_dirs):
    on, away = collections.defaultdict(list), collections.defaultdict(list)
    bands = [(0, 14), (14, 20), (20, 100)]
    for d in run_dirs:
        tp, dp = os.path.join(d, "trajectory.csv"), os.path.join(d, "decisions.csv")
        if not (os.path.exists(tp) and os.path.exists(dp)):
            continue
        decisions = {(r["episode"], r["frame"]): r for r in csv.DictReader(open(dp))}
        for r in csv.DictReader(open(tp)):
            dec = decisions.get((r["episode"], r["frame"]))
            if not dec or not dec["lead_value"]:
                continue
            v = float(dec["lead_value"])
            col, row = float(dec["lead_col"]), float(dec["lead_row"])
            bx, by = int(r["block_x"]), int(r["block_y"])
            in_image = int(r["in_image"]) == 1
            band = next(b for b in bands if b[0] <= float(r["uav_z"]) < b[1])
            if in_image and float(r["visible"]) >= 0.5 and abs(col - (bx + 0.5)) <= 1.5 and abs(row - (by + 0.5)) <= 1.5:
                on[band].append(v)
            elif not (in_image and float(r["visible"]) > 0 and abs(col - (bx + 0.5)) <= 2.5 and abs(row - (by + 0.5)) <= 2.5):
                away[band].append(v)

    def q(v):
        v = sorted(v)
        return " / ".join(f"{v[min(len(v) - 1, int(len(v) * p))]:.3f}" for p in (0.05, 0.25, 0.5, 0.75, 0.95))

    print("| altitude (m) | lead on the target: frames, p5 / p25 / p50 / p75 / p95 | lead elsewhere: frames, p5 / p25 / p50 / p75 / p95 |")
    print("|---|---|---|")
    for b in bands:
        if on[b] or away[b]:
            print(f"| {b[0]}-{b[1]} | {len(on[b])}, {q(on[b]) if on[b] else '-'} | {len(away[b])}, {q(away[b]) if away[b] else '-'} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dirs", nargs="+")
    ap.add_argument("--last", type=int, default=600)
    ap.add_argument("--lead-values", action="store_true")
    a = ap.parse_args()
    if a.lead_values:
        lead_values(a.run_dirs)
        return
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
