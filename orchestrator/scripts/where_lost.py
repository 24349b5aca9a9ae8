#!/usr/bin/env python3
"""Where the failed episodes of cel runs lose the target: for each failed episode, what follows
the last frame at which truth saw the target tracked, as a partition (docs/cognition.md, "Where
the tuning set's failures begin"), and whether the episode holds a false recovery (the AEM
handed back while the memory's lead was more than 2.5 blocks from the target, or the target
was out of the image). Reads the run directories' summary.json, trajectory.csv and
decisions.csv (cel run and cel eval write them), standard library only.

    python3 orchestrator/scripts/where_lost.py RUN_DIR [RUN_DIR ...]
    python3 orchestrator/scripts/where_lost.py RUN_DIR --timeline EPISODE [--step 30]

Categories, from the 90 frames after the last tracked one and the rest of the episode:
- "under cover, never seen again": hidden by an obstacle in 45 or more of the 90, and no later
  frame with the target at least 40 % visible in the image;
- "under cover, out in view without a lead": hidden as above, seen again later, and the lead
  on it in under half of those frames;
- "under cover, found again and lost": hidden as above, seen again with the lead on it;
- "at altitude, lead on the target": not hidden, the lead on the visible target in 100 or more
  of the last 600 frames, the UAV above 25 m when tracking was lost;
- "walked under the UAV": out of the image within 6 m of the UAV in 30 or more of the 90;
- "other".

Each failure's line also says, of the frames after the last tracked one, how many show the
target in the open outside the image and how many a rule flew, and whether the network flew 200
or more of the next 300 frames with the memory's lead off the target (a fake peak captured the
track).

With --timeline it prints one line per STEP frames of one episode: altitude, distance to the
target, frames visible / in the image / tracked / with a lead / with the lead on the target,
the occluder, and the decision modes (mode, rule) and AEM states (decisions.csv's codes).
"""
import argparse
import collections
import csv
import json
import os

VISIBLE = 0.4


def load(run):
    with open(os.path.join(run, "summary.json")) as f:
        summary = json.load(f)
    failed = {e["episode"]: e for e in summary["episode_results"] if not e["success"]}
    traj, dec = collections.defaultdict(dict), collections.defaultdict(dict)
    with open(os.path.join(run, "trajectory.csv")) as f:
        for r in csv.DictReader(f):
            traj[int(r["episode"])][int(r["frame"])] = r
    with open(os.path.join(run, "decisions.csv")) as f:
        for r in csv.DictReader(f):
            dec[int(r["episode"])][int(r["frame"])] = r
    return failed, traj, dec


def distance(r):
    dx = float(r["target_x"]) - float(r["uav_x"])
    dy = float(r["target_y"]) - float(r["uav_y"])
    return (dx * dx + dy * dy) ** 0.5


def lead_on_target(t, d):
    """The memory's lead within 2.5 blocks of the target's block, the target in the image."""
    if not d or not d.get("lead_value") or t["in_image"] != "1":
        return False
    col, row = float(d["lead_col"]), float(d["lead_row"])
    return abs(col - (int(t["block_x"]) + 0.5)) <= 2.5 and abs(row - (int(t["block_y"]) + 0.5)) <= 2.5


def seen(t):
    return float(t["visible"]) >= VISIBLE


def false_recoveries(t, d):
    n = 0
    for f in sorted(d):
        if d[f]["aem"] == "2" and d.get(f - 1, {}).get("aem") != "2" and f in t:
            if not lead_on_target(t[f], d[f]):
                n += 1
    return n


def classify(t, d):
    frames = sorted(t)
    tracked = [f for f in frames if t[f]["tracking"] == "1"]
    last = tracked[-1] if tracked else 0
    after = [f for f in frames if last < f <= last + 90]
    hidden = sum(t[f]["occluder"] != "-1" for f in after)
    later = [f for f in frames if f > last and seen(t[f])]
    with_lead = sum(lead_on_target(t[f], d.get(f)) for f in later)
    tail = frames[-600:]
    lead_tail = sum(seen(t[f]) and lead_on_target(t[f], d.get(f)) for f in tail)
    under = sum(t[f]["in_image"] == "0" and distance(t[f]) < 6.0 for f in after)
    if hidden >= 45:
        if not later:
            return last, "under cover, never seen again"
        if with_lead * 2 < len(later):
            return last, "under cover, out in view without a lead"
        return last, "under cover, found again and lost"
    if lead_tail >= 100 and float(t[last]["uav_z"]) > 25.0:
        return last, "at altitude, lead on the target"
    if under >= 30:
        return last, "walked under the UAV"
    return last, "other"


def who_flies(t, d, last):
    """After the last tracked frame: frames with the target in the open outside the image,
    frames a rule flies, and whether the network flew 200 or more of the next 300 frames
    with the memory's lead off the target (a fake peak captured the track)."""
    after = [f for f in sorted(t) if f > last]
    open_out = sum(t[f]["occluder"] == "-1" and t[f]["in_image"] == "0" for f in after)
    ruled = sum(d.get(f, {}).get("mode") == "1" for f in after)
    soon = [f for f in after if f <= last + 300]
    captured = sum(
        1
        for f in soon
        if d.get(f, {}).get("mode") == "0" and d[f]["lead_col"] != "" and not lead_on_target(t[f], d[f])
    ) >= 200
    return open_out, ruled, len(after), captured


def timeline(t, d, step):
    frames = sorted(t)
    for start in range(0, frames[-1] + 1, step):
        chunk = [f for f in range(start, start + step) if f in t]
        if not chunk:
            continue
        r = t[chunk[0]]
        count = lambda p: sum(1 for f in chunk if p(f))
        modes = collections.Counter((d.get(f, {}).get("mode", "?"), d.get(f, {}).get("rule", "?")) for f in chunk)
        aem = collections.Counter(d.get(f, {}).get("aem", "?") for f in chunk)
        print(
            f"f{start:5d} z{float(r['uav_z']):5.1f} d{distance(r):5.1f}"
            f" visible{count(lambda f: seen(t[f])):3d} in_image{count(lambda f: t[f]['in_image'] == '1'):4d}"
            f" tracked{count(lambda f: t[f]['tracking'] == '1'):3d}"
            f" lead{count(lambda f: bool(d.get(f, {}).get('lead_value'))):4d}"
            f" on_target{count(lambda f: lead_on_target(t[f], d.get(f))):3d}"
            f" occluder{r['occluder']:>3} modes {dict(modes)} aem {dict(aem)}"
        )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--timeline", type=int, help="one episode's frames instead of the partition")
    ap.add_argument("--step", type=int, default=30)
    args = ap.parse_args()
    totals, with_false, captures = collections.Counter(), 0, 0
    for run in args.runs:
        failed, traj, dec = load(run)
        if args.timeline is not None:
            timeline(traj[args.timeline], dec[args.timeline], args.step)
            continue
        for ep in sorted(failed):
            t, d = traj[ep], dec[ep]
            last, category = classify(t, d)
            fr = false_recoveries(t, d)
            with_false += fr > 0
            totals[category] += 1
            open_out, ruled, after, captured = who_flies(t, d, last)
            captures += captured
            print(
                f"{os.path.basename(os.path.normpath(run))} episode {ep} seed {failed[ep]['seed']}:"
                f" last tracked at frame {last}, {category}; false recoveries {fr};"
                f" of {after} frames after, {open_out} in the open outside the image, {ruled} flown"
                f" by a rule{'; track captured by a fake peak' if captured else ''}"
            )
    if args.timeline is None:
        print(f"{sum(totals.values())} failed episodes: " + ", ".join(f"{n} {c}" for c, n in totals.most_common()))
        print(f"{with_false} of them hold a false recovery")
        print(
            f"{captures} of them have the network fly 200 or more of the 300 frames after the loss"
            " with the lead off the target"
        )


if __name__ == "__main__":
    main()
