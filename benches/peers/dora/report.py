"""Prints the dora peer loop's figures from the source's stamps: end to end (capture to the
action back at the source) and each hop (a sender's send stamp to the next receive stamp)."""
import json
import sys

HOPS = ["simulator -> perception", "perception -> memory", "memory -> cognition",
        "cognition -> policy", "policy -> simulator"]


def pct(values, q):
    v = sorted(values)
    return v[min(len(v) - 1, int(len(v) * q))]


def main(path):
    data = json.load(open(path))
    rows = data["stamps"]
    # capture, sim send, (recv, send) x 4 relays, source recv
    e2e = [(r[-1] - r[0]) / 1e6 for r in rows]
    print(f"dora-rs peer loop: {len(rows)} frames\n")
    print("| hop | p50 us | p99 us |\n|---|---:|---:|")
    for i, name in enumerate(HOPS):
        send = r_send = 1 + 2 * i
        hop = [(r[send + 1] - r[send]) / 1e3 for r in rows]
        print(f"| {name} | {pct(hop, 0.5):.1f} | {pct(hop, 0.99):.1f} |")
    print(f"\nLoop, capture to action back: p50 {pct(e2e, 0.5):.3f} ms, p99 {pct(e2e, 0.99):.3f} ms,"
          f" max {max(e2e):.3f} ms; over 33.3 ms: {sum(1 for x in e2e if x > 33.333)}")


if __name__ == "__main__":
    main(sys.argv[1])
