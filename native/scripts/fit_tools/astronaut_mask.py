"""Hair mask of scikit-image's astronaut.png (512x512, public domain, NASA): a scripted polygon + colour rule.

    /usr/bin/python3 native/scripts/fit_tools/astronaut_mask.py [--image assets/test_images/astronaut.png]
        [--out assets/test_images/astronaut_hair_mask.png] [--preview preview.png]

Rule (pixel coordinates: x right, y down): inside the outer hair polygon, outside the face polygon, and
hair-coloured: R - B > 25 (the grey studio background has R - B < 25, the blond-brown hair 35..70) or dark
(R + G + B < 150, the hair's deep shadows). Then a 3x3 closing (dilate, erode) fills single-pixel holes
between strands. The two polygons were placed by hand
on the photograph; the colour rule does the boundary against the background.
Output: 8-bit grey PNG, 255 = hair.
"""
import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pngio import read_png, write_png  # noqa: E402

_REPO = os.path.normpath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", ".."))

# (x, y) vertices, pixels, in order around the region.
OUTER = [(148, 88), (152, 58), (166, 32), (198, 14), (240, 11), (280, 22), (300, 48), (306, 88), (302, 122),
         (288, 146), (268, 152), (230, 110), (180, 132), (156, 118)]
FACE = [(182, 96), (200, 84), (225, 80), (250, 86), (262, 100), (264, 125), (262, 150), (255, 172), (235, 190),
        (215, 190), (195, 174), (184, 150), (180, 124)]


def polygon_mask(poly, h, w):
    """Even-odd rule at pixel centres (x + 0.5, y + 0.5)."""
    yy, xx = np.mgrid[:h, :w].astype(np.float64) + 0.5
    inside = np.zeros((h, w), bool)
    n = len(poly)
    for i in range(n):
        (x0, y0), (x1, y1) = poly[i], poly[(i + 1) % n]
        if y0 == y1:
            continue
        crosses = (yy >= min(y0, y1)) & (yy < max(y0, y1))
        xc = x0 + (yy - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (xx < xc)
    return inside


def shift_or(m):
    out = m.copy()
    out[1:] |= m[:-1]
    out[:-1] |= m[1:]
    out[:, 1:] |= m[:, :-1]
    out[:, :-1] |= m[:, 1:]
    return out


def hair_mask(rgb):
    h, w = rgb.shape[:2]
    a = rgb[..., :3].astype(np.int32)
    colour = ((a[..., 0] - a[..., 2]) > 25) | (a.sum(axis=2) < 150)  # hair-coloured or deep shadow
    region = polygon_mask(OUTER, h, w) & ~polygon_mask(FACE, h, w)
    m = colour & region
    m = ~shift_or(~shift_or(m))  # closing: dilate then erode
    return m & region


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--image", default=os.path.join(_REPO, "assets", "test_images", "astronaut.png"))
    ap.add_argument("--out", default=os.path.join(_REPO, "assets", "test_images", "astronaut_hair_mask.png"))
    ap.add_argument("--preview", default="", help="also write the image with the mask tinted magenta")
    args = ap.parse_args(argv)
    rgb = read_png(args.image)
    if rgb.shape[:2] != (512, 512) or rgb.shape[2] < 3:
        raise SystemExit(f"{args.image}: expected the 512x512 RGB astronaut.png, got shape {rgb.shape}")
    m = hair_mask(rgb)
    write_png(args.out, (m * 255).astype(np.uint8))
    if args.preview:
        v = rgb[..., :3].copy()
        v[m] = (0.5 * v[m] + 0.5 * np.array([255, 0, 255])).astype(np.uint8)
        write_png(args.preview, v)
    print(f"wrote {args.out} ({int(m.sum())} hair pixels, {100.0 * m.mean():.1f}% of the image)")


if __name__ == "__main__":
    main()
