"""The source of the dora peer loop: a 480x480 RGB frame every timer tick (33 ms), written in
full each time through dora's zero-copy `send_output_raw`, its first 16 bytes the capture and
send stamps (CLOCK_MONOTONIC ns, comparable across processes). Each action that comes back
carries every relay's receive and send stamps; after FRAMES actions it writes them to
RESULT (JSON) and stops."""
import json
import os
import struct
import time

import numpy as np
from dora import Node

FRAME_BYTES = 480 * 480 * 3
FRAMES = int(os.environ.get("FRAMES", "900"))
RESULT = os.environ.get("RESULT", "dora-loop.json")


def now_ns():
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


def main():
    node = Node()
    k = 0
    rows = []
    for event in node:
        if event["type"] != "INPUT":
            continue
        if event["id"] == "tick":
            k += 1
            capture = now_ns()
            with node.send_output_raw("frame", FRAME_BYTES) as sample:
                view = memoryview(sample)
                buf = np.frombuffer(view, dtype=np.uint8)
                buf[16:] = k & 0xFF
                buf[:16] = np.frombuffer(struct.pack("<QQ", capture, now_ns()), dtype=np.uint8)
                # dora sends only once every view of the buffer is released.
                del buf
                view.release()
        elif event["id"] == "action":
            recv = now_ns()
            stamps = event["value"].to_numpy().tolist()
            rows.append(stamps + [recv])
            if len(rows) >= FRAMES:
                break
    with open(RESULT, "w") as f:
        json.dump({"frames": len(rows), "stamps": rows}, f)


if __name__ == "__main__":
    main()
