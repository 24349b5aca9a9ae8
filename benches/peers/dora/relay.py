"""A relay of the dora peer loop: takes its input, appends its receive and send stamps
(CLOCK_MONOTONIC ns) to the small message of stamps, and sends it on. The first relay reads
the frame's capture and send stamps from its first 16 bytes."""
import struct
import time

import pyarrow as pa
from dora import Node


def now_ns():
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


def main():
    node = Node()
    for event in node:
        if event["type"] != "INPUT":
            continue
        recv = now_ns()
        value = event["value"]
        if value.type == pa.uint8() and len(value) > 64:
            head = value.to_numpy(zero_copy_only=True)[:16].tobytes()
            stamps = list(struct.unpack("<QQ", head))
        else:
            stamps = value.to_numpy().tolist()
        stamps.append(recv)
        stamps.append(now_ns())
        node.send_output("out", pa.array(stamps, type=pa.uint64()))


if __name__ == "__main__":
    main()
