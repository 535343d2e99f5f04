#!/usr/bin/env python3
"""Training curves as SVG from the trainers' loss CSVs (no plotting library needed):

    python3 native/scripts/plot_losses.py RUN/checkpoints/superres_losses.csv [more.csv ...] --out DIR [--smooth 50]

One SVG per CSV (`<trainer>_losses.svg`): every loss column against the step, raw values faint, a running mean
over --smooth steps bold, log-scaled y when a column spans more than a decade. CSV layout (written by
perm train): `step,<loss columns...>,seconds`.
"""
import argparse
import csv
import math
import os
import sys

COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#17becf"]


def read_csv(path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if len(rows) < 2 or rows[0][0] != "step":
        raise ValueError("%s: expected a header 'step,...' and at least one row" % path)
    names = [n for n in rows[0][1:] if n != "seconds"]
    cols = {n: [] for n in names}
    steps = []
    if len(rows) > 2 and len(rows[-1]) < len(rows[0]):
        rows = rows[:-1]  # a run still writing: its last line may be partial
    for i, r in enumerate(rows[1:], 2):
        if len(r) != len(rows[0]):
            raise ValueError("%s:%d: %d fields, the header has %d" % (path, i, len(r), len(rows[0])))
        steps.append(int(r[0]))
        for j, n in enumerate(names, 1):
            cols[n].append(float(r[j]) if r[j] != "" else float("nan"))  # empty: a column added later
    return steps, cols


def running_mean(v, k):
    """Mean of the finite values among the last k (NaN where there are none)."""
    out, acc, n = [], 0.0, 0
    for i, x in enumerate(v):
        if math.isfinite(x):
            acc += x
            n += 1
        if i >= k and math.isfinite(v[i - k]):
            acc -= v[i - k]
            n -= 1
        out.append(acc / n if n else float("nan"))
    return out


def svg_panel(x0, y0, w, h, steps, values, name, colour, smooth):
    """One panel: axes box, ticks, the raw curve and its running mean."""
    finite = [v for v in values if math.isfinite(v)]
    if not finite:
        return ['<text x="%d" y="%d" font-size="12">%s: no finite values</text>' % (x0 + 8, y0 + 20, name)]
    lo, hi = min(finite), max(finite)
    log = lo > 0 and hi / lo > 10
    f = (lambda v: math.log10(v)) if log else (lambda v: v)
    flo, fhi = f(lo), f(hi)
    if fhi - flo < 1e-12:
        fhi = flo + 1.0
    s0, s1 = steps[0], max(steps[-1], steps[0] + 1)
    X = lambda s: x0 + 50 + (w - 60) * (s - s0) / (s1 - s0)  # noqa: E731
    Y = lambda v: y0 + h - 25 - (h - 40) * (f(v) - flo) / (fhi - flo)  # noqa: E731
    out = ['<rect x="%d" y="%d" width="%d" height="%d" fill="none" stroke="#999"/>' % (x0 + 50, y0 + 15, w - 60, h - 40)]
    out.append('<text x="%d" y="%d" font-size="13" font-weight="bold">%s%s</text>' % (
        x0 + 55, y0 + 12, name, " (log scale)" if log else ""))
    for t in range(5):
        fv = flo + (fhi - flo) * t / 4
        v = 10 ** fv if log else fv
        y = Y(v)
        out.append('<text x="%d" y="%.1f" font-size="10" text-anchor="end">%.3g</text>' % (x0 + 46, y + 3, v))
        out.append('<line x1="%d" x2="%d" y1="%.1f" y2="%.1f" stroke="#eee"/>' % (x0 + 50, x0 + w - 10, y, y))
    for t in range(5):
        s = s0 + (s1 - s0) * t / 4
        out.append('<text x="%.1f" y="%d" font-size="10" text-anchor="middle">%d</text>' % (X(s), y0 + h - 10, s))
    def path(vals, width, opacity):
        pts = ["%.1f,%.1f" % (X(s), Y(v)) for s, v in zip(steps, vals) if math.isfinite(v) and (not log or v > 0)]
        stride = max(1, len(pts) // 2000)  # keep files small: at most ~2000 vertices per curve
        return '<polyline fill="none" stroke="%s" stroke-width="%s" stroke-opacity="%s" points="%s"/>' % (
            colour, width, opacity, " ".join(pts[::stride]))
    out.append(path(values, 0.6, 0.3))
    out.append(path(running_mean(values, smooth), 1.8, 1.0))
    return out


def plot(path, out_dir, smooth):
    steps, cols = read_csv(path)
    trainer = os.path.basename(path).replace("_losses.csv", "")
    W, H = 640, 180
    parts = ['<svg xmlns="http://www.w3.org/2000/svg" width="%d" height="%d" font-family="sans-serif">' % (
        W, H * len(cols) + 30), '<rect width="100%" height="100%" fill="white"/>',
        '<text x="10" y="20" font-size="15">%s: losses per step (running mean over %d steps)</text>' % (trainer, smooth)]
    for i, (name, vals) in enumerate(cols.items()):
        parts += svg_panel(0, 30 + i * H, W, H, steps, vals, name, COLOURS[i % len(COLOURS)], smooth)
    parts.append("</svg>")
    os.makedirs(out_dir, exist_ok=True)
    dst = os.path.join(out_dir, trainer + "_losses.svg")
    with open(dst, "w") as f:
        f.write("\n".join(parts) + "\n")
    return dst


def main(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("csv", nargs="+")
    ap.add_argument("--out", required=True)
    ap.add_argument("--smooth", type=int, default=50)
    a = ap.parse_args(argv)
    if a.smooth < 1:
        ap.error("--smooth must be >= 1")
    for p in a.csv:
        try:
            print(plot(p, a.out, a.smooth))
        except (OSError, ValueError) as err:
            print("plot_losses: %s" % err, file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
