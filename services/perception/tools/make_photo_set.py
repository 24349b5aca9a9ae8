#!/usr/bin/env python3
"""Real-photograph test set for the perception stage (SFC).

Cuts target templates from one scikit-image sample photograph (astronaut) and pastes scaled
(0.5x..1.5x) and rotated copies at random positions into random crops of the other sample
photographs. Writes, into OUT:

  template_K.ppm      the templates (binary PPM, P6), each at most 64x64
  frame_NNNN.ppm      the frames (P6), SIZE x SIZE
  truth.csv           one row per frame: file, template, cx, cy, width, height, angle_deg,
                      scale, background (cx = cy = -1 and width = height = 0 when the frame
                      holds no copy: a "hidden target" frame)
  coverage.csv        one row per frame: file, then the share of each of the 15x15 blocks
                      (row-major) covered by the pasted copy, from the paste mask

Needs numpy and scikit-image (pip install scikit-image). Deterministic for a given --seed.

  python3 services/perception/tools/make_photo_set.py --out /tmp/photo_set --frames 300
"""

import argparse
import csv
import os

import numpy as np
from skimage import data, transform

GRID = 15
TEMPLATE_SIDE = 64

# Regions of astronaut() (x0, y0, x1, y1): the mission patch on the orange suit, the face,
# and the corner of the flag.
TEMPLATE_REGIONS = {
    "patch": (120, 335, 220, 435),
    "face": (165, 55, 285, 185),
    "flag": (0, 0, 90, 120),
}


def backgrounds():
    """The other sample photographs (colour ones as they are; grey textures tinted)."""
    out = {
        "coffee": data.coffee(),
        "chelsea": data.chelsea(),
        "rocket": data.rocket(),
        "immunohistochemistry": data.immunohistochemistry(),
        "retina": data.retina(),
        "hubble_deep_field": data.hubble_deep_field(),
        "motorcycle": data.stereo_motorcycle()[0],
    }
    tints = {"grass": (0.55, 0.8, 0.4), "gravel": (0.8, 0.75, 0.65), "brick": (0.85, 0.6, 0.5)}
    for name, tint in tints.items():
        grey = getattr(data, name)().astype(np.float32)
        rgb = np.stack([grey * t for t in tint], axis=-1)
        out[name] = np.clip(rgb, 0, 255).astype(np.uint8)
    return out


def to_u8(img):
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


def write_ppm(path, img):
    h, w, _ = img.shape
    with open(path, "wb") as f:
        f.write(b"P6\n%d %d\n255\n" % (w, h))
        f.write(np.ascontiguousarray(img, dtype=np.uint8).tobytes())


def fit_side(w, h, side):
    s = side / max(w, h)
    return max(1, round(w * s)), max(1, round(h * s))


def random_crop(rng, img, size):
    h, w = img.shape[:2]
    # Rescale so the short side is 1..1.5x the frame, then crop.
    s = size / min(h, w) * rng.uniform(1.0, 1.5)
    nh, nw = max(size, int(round(h * s))), max(size, int(round(w * s)))
    scaled = to_u8(transform.resize(img, (nh, nw), order=1, anti_aliasing=s < 1))
    y0 = rng.integers(0, nh - size + 1)
    x0 = rng.integers(0, nw - size + 1)
    return scaled[y0 : y0 + size, x0 : x0 + size].copy()


def block_coverage(mask):
    """Share of each block (geometry.rs convention) covered by mask."""
    h, w = mask.shape
    cov = np.zeros((GRID, GRID))
    for r in range(GRID):
        y0, y1 = r * h // GRID, (r + 1) * h // GRID
        for c in range(GRID):
            x0, x1 = c * w // GRID, (c + 1) * w // GRID
            cov[r, c] = mask[y0:y1, x0:x1].mean()
    return cov


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--size", type=int, default=480)
    ap.add_argument("--scale-min", type=float, default=0.5)
    ap.add_argument("--scale-max", type=float, default=1.5)
    ap.add_argument("--hidden-share", type=float, default=0.2, help="share of frames without a copy")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()

    rng = np.random.default_rng(args.seed)
    os.makedirs(args.out, exist_ok=True)
    source = data.astronaut()
    names = list(TEMPLATE_REGIONS)
    crops = []
    for k, name in enumerate(names):
        x0, y0, x1, y1 = TEMPLATE_REGIONS[name]
        crop = source[y0:y1, x0:x1]
        crops.append(crop)
        tw, th = fit_side(x1 - x0, y1 - y0, TEMPLATE_SIDE)
        template = to_u8(transform.resize(crop, (th, tw), order=1, anti_aliasing=True))
        write_ppm(os.path.join(args.out, f"template_{k}.ppm"), template)

    bgs = backgrounds()
    bg_names = sorted(bgs)
    size = args.size
    with open(os.path.join(args.out, "truth.csv"), "w", newline="") as tf, open(
        os.path.join(args.out, "coverage.csv"), "w", newline=""
    ) as cf:
        truth = csv.writer(tf)
        cover = csv.writer(cf)
        truth.writerow(["file", "template", "cx", "cy", "width", "height", "angle_deg", "scale", "background"])
        cover.writerow(["file"] + [f"b{r}_{c}" for r in range(GRID) for c in range(GRID)])
        for i in range(args.frames):
            bg = bg_names[rng.integers(len(bg_names))]
            frame = random_crop(rng, bgs[bg], size)
            k = int(rng.integers(len(names)))
            fname = f"frame_{i:04d}.ppm"
            mask_full = np.zeros((size, size), dtype=bool)
            if rng.uniform() < args.hidden_share:
                truth.writerow([fname, k, -1, -1, 0, 0, 0, 0, bg])
            else:
                scale = rng.uniform(args.scale_min, args.scale_max)
                angle = rng.uniform(0.0, 360.0)
                crop = crops[k]
                tw, th = fit_side(crop.shape[1], crop.shape[0], TEMPLATE_SIDE)
                w, h = max(2, round(tw * scale)), max(2, round(th * scale))
                copy = transform.resize(crop, (h, w), order=1, anti_aliasing=True)
                # Counter-clockwise on screen, canvas grown to hold the whole copy.
                rot = transform.rotate(copy, angle, resize=True, order=1)
                mask = transform.rotate(np.ones((h, w)), angle, resize=True, order=0) > 0.5
                rh, rw = mask.shape
                x0 = int(rng.integers(0, size - rw + 1))
                y0 = int(rng.integers(0, size - rh + 1))
                region = frame[y0 : y0 + rh, x0 : x0 + rw]
                region[mask] = to_u8(rot)[mask]
                mask_full[y0 : y0 + rh, x0 : x0 + rw] = mask
                cx, cy = x0 + rw / 2.0, y0 + rh / 2.0
                truth.writerow([fname, k, f"{cx:.1f}", f"{cy:.1f}", w, h, f"{angle:.1f}", f"{scale:.3f}", bg])
            cover.writerow([fname] + [f"{v:.4f}" for v in block_coverage(mask_full).ravel()])
            write_ppm(os.path.join(args.out, fname), frame)
    print(f"wrote {args.frames} frames and {len(names)} templates to {args.out}")


if __name__ == "__main__":
    main()
