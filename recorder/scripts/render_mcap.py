#!/usr/bin/env python3
"""Renders one moment of a cel recording as a PNG, as Foxglove would show it side by side: the
camera image (/camera/image), the SFC's raw similarity map S_t^raw (/perception/similarity)
and the SCM's fused map S_t (/memory/fused), the maps as 15 x 15 heat maps (dark: 0, yellow:
the map's largest value or 1, whichever is larger).

    pip install mcap mcap-protobuf-support
    python3 recorder/scripts/render_mcap.py RUN.mcap OUT.png [--image N]

N picks the N-th recorded camera image (default: the middle one); the maps are those of the
same frame (the same capture stamp), else the first after it. Only the standard library and the two `mcap`
packages: the PNG is written with zlib.
"""
import argparse
import struct
import sys
import zlib

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

CELL = 32  # pixels per map cell: 15 cells = 480 px, the camera's side


def colour(v):
    """A viridis-like ramp from dark blue through teal to yellow, v in [0, 1]."""
    stops = [(0.0, (68, 1, 84)), (0.33, (49, 104, 142)), (0.66, (53, 183, 121)), (1.0, (253, 231, 37))]
    v = min(1.0, max(0.0, v))
    for (a, ca), (b, cb) in zip(stops, stops[1:]):
        if v <= b:
            t = (v - a) / (b - a)
            return tuple(int(ca[i] + t * (cb[i] - ca[i])) for i in range(3))
    return stops[-1][1]


def grid_values(grid):
    """The float32 field of a foxglove.Grid as rows of values."""
    field = grid.fields[0]
    cols = grid.column_count
    rows = len(grid.data) // grid.row_stride
    out = []
    for r in range(rows):
        row = []
        for c in range(cols):
            at = r * grid.row_stride + c * grid.cell_stride + field.offset
            row.append(struct.unpack_from("<f", grid.data, at)[0])
        out.append(row)
    return out


def heat_map(values, side):
    """RGB rows of `side` x `side` pixels. Grid row 0 is the map's first row (the image's top)."""
    peak = max(1.0, max(max(r) for r in values))
    n = len(values)
    cell = side // n
    rows = []
    for y in range(side):
        r = min(n - 1, y // cell)
        line = bytearray()
        for x in range(side):
            c = min(n - 1, x // cell)
            rgb = colour(values[r][c] / peak)
            # A thin dark line between cells, as a grid.
            if x % cell == 0 or y % cell == 0:
                rgb = tuple(v // 2 for v in rgb)
            line.extend(rgb)
        rows.append(line)
    return rows


def write_png(path, width, height, rows):
    raw = b"".join(b"\x00" + bytes(r) for r in rows)

    def chunk(kind, data):
        c = struct.pack(">I", len(data)) + kind + data
        return c + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n"
    png += chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 9))
    png += chunk(b"IEND", b"")
    with open(path, "wb") as f:
        f.write(png)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recording")
    ap.add_argument("out")
    ap.add_argument("--image", type=int, default=None, help="the N-th recorded camera image")
    a = ap.parse_args()
    decoders = DecoderFactory()
    images, maps = [], {"/perception/similarity": [], "/memory/fused": []}
    with open(a.recording, "rb") as f:
        reader = make_reader(f, decoder_factories=[decoders])
        for schema, channel, message, decoded in reader.iter_decoded_messages(
            topics=["/camera/image", "/perception/similarity", "/memory/fused"]
        ):
            if channel.topic == "/camera/image":
                images.append((message.log_time, decoded))
            else:
                maps[channel.topic].append((message.log_time, decoded))
    if not images:
        sys.exit(f"{a.recording}: no camera image recorded")
    index = len(images) // 2 if a.image is None else a.image
    if not 0 <= index < len(images):
        sys.exit(f"--image {index}: the recording holds images 0-{len(images) - 1}")
    t, img = images[index]
    if img.encoding != "rgb8":
        sys.exit(f"image encoding {img.encoding}: only rgb8 is rendered")
    side = img.height
    panels = [[bytes(img.data[y * img.step : y * img.step + img.width * 3]) for y in range(img.height)]]
    for topic in ["/perception/similarity", "/memory/fused"]:
        stamp = lambda m: (m.timestamp.seconds, m.timestamp.nanos)
        same = [g for (_, g) in maps[topic] if stamp(g) == stamp(img)]
        after = same or [g for (lt, g) in maps[topic] if lt >= t]
        if not after:
            sys.exit(f"{a.recording}: no {topic} after image {index}")
        panels.append(heat_map(grid_values(after[0]), side))
    gap = bytes([255, 255, 255] * 8)
    rows = [gap.join(p[y] for p in panels) for y in range(side)]
    width = img.width + 2 * side + 2 * 8
    write_png(a.out, width, side, rows)
    print(f"{a.out}: image {index} of {len(images)}, {width} x {side}")


if __name__ == "__main__":
    main()
