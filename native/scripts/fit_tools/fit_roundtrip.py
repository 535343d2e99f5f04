"""Image-fit round trip through Cycles: a known groom rendered in headless Blender, fitted back by `perm fit-image`.

    PYTHONPATH=build/python /usr/bin/python3 native/scripts/fit_tools/fit_roundtrip.py --out DIR \
        [--cli build/bin/perm] [--size 384] [--samples 8] [--strands 2000] [--iterations 150] [--lr 0.002]

1. roots: `perm roots` (one root set shared by the target and the start, so strands correspond one to one);
2. target: `perm groom sample` (long_straight, seed 3), 50 points per strand; start: another style on the
   same roots (layered, seed 11);
3. camera: `perm camera` (front-right view of our head), written as JSON;
4. Cycles: render_fit_target.py in `blender -b` (RGBA PNG, alpha = the hair not hidden by the head);
5. fit: `perm fit-image target.png --camera cam.json --init start.data` (Adam on the points, roots fixed);
   with --model M instead: target = `perm generate M --seed S`, start = θ_avg, β_avg, fit = fit-image --model;
6. report, for the start and the fit:
   - iou: hard mask IoU of the hair (perm.fit.render_conditions with the head hiding hair behind it, > 0.5)
     against the Cycles alpha (> 0.5);
   - orient_gt_deg: mean angle (degrees, 180-degree symmetric) between the rendered 2D strand direction and
     that of the known strands, over pixels of the target mask covered by both renders;
   - orient_img_deg: the same against the Gabor orientation map of the Cycles image (what the fit sees),
     weighted by its confidence;
   - pos_mm: mean 3D distance (mm) between corresponding points of the fitted and the known strands;
     pos_visible_mm: the same over the known points the camera sees (in the image, in front of the head);
   - cover_mm: mean distance (mm) from the seen known points (2000 drawn) to the nearest fitted point (of 20000
     drawn), a correspondence-free measure: a silhouette fit may cover the target with other strands.
The metrics are computed here from the files, not taken from the fit's own log.
Frames: everything in ours (metres, +Z up, face -Y). Pixels: top-left origin, v down (docs/FIT.md).
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import time

import numpy as np

_HERE = os.path.dirname(os.path.abspath(__file__))
_REPO = os.path.normpath(os.path.join(_HERE, "..", "..", ".."))
sys.path.insert(0, _HERE)
from pngio import read_png  # noqa: E402

RENDER_SCRIPT = os.path.join(_HERE, "render_fit_target.py")


def _run(cmd, log):
    t0 = time.time()
    p = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    log.append((cmd, p.stdout, time.time() - t0))
    if p.returncode != 0:
        raise RuntimeError(f"command failed ({p.returncode}): {' '.join(cmd)}\n{p.stdout[-3000:]}")
    return p.stdout


def orientation_error_deg(o_a, o_b, weight):
    """Mean angle (degrees) between two doubled-angle fields (H, W, 2) where weight (H, W) > 0, weighted."""
    na = np.linalg.norm(o_a, axis=2)
    nb = np.linalg.norm(o_b, axis=2)
    w = weight * (na > 1e-3) * (nb > 1e-3)
    if w.sum() <= 0:
        return float("nan")
    cos2 = np.clip((o_a * o_b).sum(axis=2) / np.maximum(na * nb, 1e-12), -1.0, 1.0)
    ang = 0.5 * np.degrees(np.arccos(cos2))  # doubled angle -> strand angle in [0, 90]
    return float((ang * w).sum() / w.sum())


def visible_points(points, cam_json, occluder):
    """(P,) bool: points (P, 3) that project into the image in front of the head (depth < occluder depth)."""
    R = np.array(cam_json["rotation"], np.float64).reshape(3, 3)
    c = points @ R.T + np.array(cam_json["translation"], np.float64)
    d = -c[:, 2]
    ok = d > 1e-3
    u = cam_json["cx"] + cam_json["fx"] * c[:, 0] / np.where(ok, d, 1)
    v = cam_json["cy"] - cam_json["fy"] * c[:, 1] / np.where(ok, d, 1)
    H, W = occluder.shape
    ok &= (u >= 0) & (u < W) & (v >= 0) & (v < H)
    j, i = np.clip(u.astype(int), 0, W - 1), np.clip(v.astype(int), 0, H - 1)
    return ok & (d < occluder[i, j])


def nearest_distance(a, b, chunk=256):
    """(len(a),) Euclidean distance from every row of a (n, 3) to its nearest row of b (m, 3)."""
    out = np.empty(len(a))
    bb = (b * b).sum(axis=1)
    for k in range(0, len(a), chunk):
        x = a[k:k + chunk]
        d2 = (x * x).sum(axis=1)[:, None] + bb[None, :] - 2.0 * x @ b.T
        out[k:k + chunk] = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
    return out


def match_by_root(a, b):
    """Corresponding points of two Strands: strands with the same root (to 1 um) and point count.
    Returns (index into a's points, index into b's points, fraction of b's strands matched), or (None, None, 0)."""
    def strands_of(s):
        pts = np.asarray(s.points).reshape(-1, 3)
        off = np.asarray(s.offsets)
        return pts, off
    pa, oa = strands_of(a)
    pb, ob = strands_of(b)
    key = lambda r: tuple(np.round(r * 1e6).astype(np.int64))  # noqa: E731
    where = {key(pb[ob[j]]): j for j in range(len(ob) - 1)}
    ia, ib, n = [], [], 0
    for i in range(len(oa) - 1):
        j = where.get(key(pa[oa[i]]))
        if j is None or oa[i + 1] - oa[i] != ob[j + 1] - ob[j]:
            continue
        ia.append(np.arange(oa[i], oa[i + 1]))
        ib.append(np.arange(ob[j], ob[j + 1]))
        n += 1
    if n == 0:
        return None, None, 0.0
    return np.concatenate(ia), np.concatenate(ib), n / max(1, len(ob) - 1)


def metrics(perm, strands, gt, cam, head, target_mask, gt_orient, img_orient, img_conf, visible=None):
    """Metrics of `strands` against the target; see the module docstring."""
    ren = perm.fit.render_conditions(strands, cam, head=head)
    m = ren["mask"] > 127
    t = target_mask > 0.5
    iou = float((m & t).sum() / max(1, (m | t).sum()))
    o = perm.fit.rasterize(strands, cam)["orientation"]
    orient_gt = orientation_error_deg(o, gt_orient, t.astype(np.float64))
    orient_img = orientation_error_deg(o, img_orient, t * img_conf)
    p = np.asarray(strands.points).reshape(-1, 3)
    q = np.asarray(gt.points).reshape(-1, 3)
    pm, qm, matched = match_by_root(strands, gt)
    if pm is None:
        return {"iou": iou, "orient_gt_deg": orient_gt, "orient_img_deg": orient_img, "pos_mm": float("nan"),
                "pos_visible_mm": float("nan"), "cover_mm": float("nan"), "matched": 0.0}
    e = np.linalg.norm(p[pm] - q[qm], axis=1)
    vq = visible[qm] if visible is not None else None
    vis = float(1e3 * e[vq].mean()) if vq is not None and vq.any() else float("nan")
    # Coverage: how far the seen known hair is from the nearest fitted hair (no correspondence; fixed subsets).
    rng = np.random.default_rng(0)
    seen = q[visible] if visible is not None and visible.any() else q
    a = seen[rng.choice(len(seen), min(2000, len(seen)), replace=False)].astype(np.float64)
    b = p[rng.choice(len(p), min(20000, len(p)), replace=False)].astype(np.float64)
    cover = float(1e3 * nearest_distance(a, b).mean())
    return {"iou": iou, "orient_gt_deg": orient_gt, "orient_img_deg": orient_img, "pos_mm": float(1e3 * e.mean()),
            "pos_visible_mm": vis, "cover_mm": cover, "matched": matched}


def evaluate(out):
    """Metrics of start.data and fit.data in folder `out` against target.data / target.png / camera.json."""
    import perm

    f = lambda name: os.path.join(out, name)  # noqa: E731
    cam = perm.Camera.load(f("camera.json"))
    head = perm.Head.load(os.path.join(_REPO, "assets", "head"))
    rgba = read_png(f("target.png"))
    if rgba.shape[2] != 4:
        raise RuntimeError(f"{f('target.png')}: expected RGBA (film_transparent), got {rgba.shape[2]} channels")
    target_mask = rgba[..., 3].astype(np.float32) / 255.0
    gt = perm.io.read_hair(f("target.data"))
    gt_orient = perm.fit.rasterize(gt, cam)["orientation"]
    phi, conf = perm.fit.orientation_map(np.ascontiguousarray(rgba[..., :3]))  # as perm fit-image computes it
    img_orient = np.stack([np.cos(2 * phi), np.sin(2 * phi)], axis=2)
    with open(f("camera.json")) as fh:
        occ = np.asarray(perm.fit.occluder_depth(head, cam))
        visible = visible_points(np.asarray(gt.points, np.float64).reshape(-1, 3), json.load(fh), occ)
    args = (gt, cam, head, target_mask, gt_orient, img_orient, conf, visible)
    return {
        "start": metrics(perm, perm.io.read_hair(f("start.data")), *args),
        "fit": metrics(perm, perm.io.read_hair(f("fit.data")), *args),
        "target_pixels": int((target_mask > 0.5).sum()),
        "visible_points": float(visible.mean()),
    }


def run(out, cli, blender="blender", size=256, samples=8, strands=2000, iterations=60, lr=0.002,
        target=("long_straight", 3), start=("layered", 11), radius_m=0.0008, threads=2, model=None,
        model_seed=1, warmup=20, model_truncation=0.7, fit_args=(), target_groom=None):
    """The whole round trip in folder `out`; returns a dict of metrics (start, fit), timings and paths.
    model (a model file): the target is `perm generate model --seed model_seed --truncation model_truncation` at `strands`
    roots, the start its averages θ_avg, β_avg, and the fit `perm fit-image --model` (warmup + iterations
    steps, its own learning rate); strands then correspond by root (the bald filter may drop some). fit_args: more
    `perm fit-image` options for the fit (not the start), e.g. ("--init-theta-from-prior",). target_groom (family,
    seed), with a model: the target is that groom-engine style at the same roots (100 points) instead of a sample
    of the model, a target the model did not make."""
    os.makedirs(out, exist_ok=True)
    log = []
    head_dir = os.path.join(_REPO, "assets", "head")
    f = lambda name: os.path.join(out, name)  # noqa: E731
    if model is None:
        _run([cli, "roots", "--count", str(strands), "--seed", "0", "--out", f("roots.txt")], log)
        for name, (family, seed) in (("target.data", target), ("start.data", start)):
            _run([cli, "groom", "sample", "--seed", str(seed), "--family", family, "--roots-file", f("roots.txt"),
                  "--points", "50", "--head", head_dir, "-o", f(name)], log)
    elif target_groom is not None:  # a groom at the roots fit-image --model draws (head.sample_roots(strands, 0))
        _run([cli, "roots", "--count", str(strands), "--seed", "0", "--out", f("roots.txt")], log)
        _run([cli, "groom", "sample", "--seed", str(target_groom[1]), "--family", target_groom[0], "--roots-file",
              f("roots.txt"), "--points", "100", "--head", head_dir, "-o", f("target.data")], log)
    else:  # fit-image --model and generate both draw their roots as head.sample_roots(strands, 0)
        _run([cli, "generate", model, "--head", head_dir, "--seed", str(model_seed), "--truncation", str(model_truncation),
              "--roots", str(strands), "--out", f("target.data")], log)
    _run([cli, "camera", "--eye", "0.25", "-0.75", "0.05", "--target", "0", "0", "-0.03", "--fov", "32",
          "--width", str(size), "--height", str(size), "--out", f("camera.json")], log)
    t0 = time.time()
    _run([blender, "-b", "--factory-startup", "-noaudio", "-P", RENDER_SCRIPT, "--", "--hair", f("target.data"),
          "--camera", f("camera.json"), "--head", os.path.join(head_dir, "head.obj"), "--out", f("target.png"),
          "--samples", str(samples), "--radius", str(radius_m), "--threads", str(threads)], log)
    render_s = time.time() - t0
    if not os.path.exists(f("target.png")):
        raise RuntimeError(f"Blender wrote no {f('target.png')}:\n{log[-1][1][-3000:]}")
    t0 = time.time()
    if model is None:
        _run([cli, "fit-image", f("target.png"), "--camera", f("camera.json"), "--init", f("start.data"),
              "--iterations", str(iterations), "--lr", str(lr), "--head", head_dir, "--out", f("fit.data"),
              "--overlay", f("overlay.png")], log)
    else:
        common = [cli, "fit-image", f("target.png"), "--camera", f("camera.json"), "--model", model, "--roots",
                  str(strands), "--head", head_dir]
        _run(common + ["--warmup", "0", "--iterations", "0", "--out", f("start.data")], log)  # θ_avg, β_avg
        _run(common + ["--warmup", str(warmup), "--iterations", str(iterations), "--out", f("fit.data"),
                       "--overlay", f("overlay.png"), "--params", f("fit.json"), *fit_args], log)
    fit_s = time.time() - t0

    res = evaluate(out)
    res.update({"render_s": render_s, "fit_s": fit_s, "size": size, "samples": samples, "strands": strands,
                "iterations": iterations, "lr": lr, "model": model, "fit_args": list(fit_args),
                "target": (list(target_groom) if target_groom else [model, model_seed, model_truncation]) if model
                else list(target), "start_style": "averages" if model else list(start)})
    with open(f("roundtrip.json"), "w") as fh:
        json.dump(res, fh, indent=1)
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description="Cycles round trip of the image fit (see the module docstring)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--cli", default=os.environ.get("PERM_CLI", os.path.join(_REPO, "build", "bin", "perm")))
    ap.add_argument("--blender", default=shutil.which("blender") or "blender")
    ap.add_argument("--size", type=int, default=384)
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--strands", type=int, default=2000)
    ap.add_argument("--iterations", type=int, default=150)
    ap.add_argument("--lr", type=float, default=0.002, help="point fit: Adam step, metres")
    ap.add_argument("--model", default=None, help="fit a model's own output through theta, beta instead")
    ap.add_argument("--model-seed", type=int, default=1)
    ap.add_argument("--warmup", type=int, default=20, help="with --model: theta-only steps")
    ap.add_argument("--model-truncation", type=float, default=0.7, help="with --model: the target's truncation psi")
    ap.add_argument("--fit-arg", action="append", default=[], help="with --model: one more perm fit-image option "
                    "for the fit, e.g. --fit-arg=--init-theta-from-prior (repeatable)")
    ap.add_argument("--target-groom", default=None, metavar="FAMILY:SEED",
                    help="with --model: the target is this groom-engine style instead of a sample of the model")
    a = ap.parse_args(argv)
    groom = None
    if a.target_groom:
        fam, _, sd = a.target_groom.partition(":")
        groom = (fam, int(sd))
    r = run(a.out, a.cli, a.blender, a.size, a.samples, a.strands, a.iterations, a.lr, model=a.model,
            model_seed=a.model_seed, warmup=a.warmup, model_truncation=a.model_truncation, fit_args=a.fit_arg,
            target_groom=groom)
    print("| | mask IoU | orientation error vs known strands (deg) | vs image Gabor map (deg) | 3D position error, "
          "all points (mm) | seen points (mm) | seen hair to nearest fitted point (mm) |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for k in ("start", "fit"):
        m = r[k]
        print(f"| {k} | {m['iou']:.3f} | {m['orient_gt_deg']:.1f} | {m['orient_img_deg']:.1f} | {m['pos_mm']:.1f} | "
              f"{m['pos_visible_mm']:.1f} | {m['cover_mm']:.1f} |")
    print(f"render {r['render_s']:.1f} s, fit {r['fit_s']:.1f} s ({r['iterations']} iterations, {r['size']}^2, "
          f"{r['strands']} strands)")


if __name__ == "__main__":
    main()
