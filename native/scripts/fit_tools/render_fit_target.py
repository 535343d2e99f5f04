"""Cycles render of a hair file seen by a perm camera file: the target image of the image-fit round trip.

    blender -b --factory-startup -P native/scripts/fit_tools/render_fit_target.py -- \
        --hair HAIR.data --camera cam.json --head assets/head/head.obj --out target.png \
        [--samples 8] [--radius 0.0004] [--melanin 0.5] [--threads 2]

Writes an RGBA PNG of the camera's size: RGB = the hair lit by three area lights (Principled Hair BSDF),
alpha = the hair's coverage (film_transparent). The head is in the scene with a holdout material, so it
hides the hair behind it and leaves alpha 0 where it is: the alpha is exactly the hair mask a fit sees.

Camera: the explicit form `perm camera` writes (fx fy cx cy, rotation = world-to-camera R, translation t;
our frame = Blender's). The Blender camera gets matrix_world = [R^T | -R^T t], lens = fx * 36 / max(W, H)
with a 36 mm sensor and sensor fit AUTO, and the lens shift that puts the principal point at (cx, cy), so
Blender's image and perm::fit::Camera::project agree to the pixel (docs/FIT.md, "Camera").
Hair file: USC/Perm .data (int32 count, per strand int32 n + n*3 float32, metres, our frame).
Runs in Blender 3.4 and 4.x (the add-on's Curves writer).
"""
import argparse
import json
import os
import struct
import sys

import bpy
import mathutils
import numpy as np

_here = os.path.dirname(os.path.abspath(__file__))
_repo = os.path.normpath(os.path.join(_here, "..", "..", ".."))
sys.path.insert(0, os.path.join(_repo, "addon"))
sys.path.insert(0, os.path.join(_repo, "native", "scripts"))
from perm_hair.curves import hair_material, make_curves  # noqa: E402
from render_common import add_area_lights, import_obj  # noqa: E402


def parse_args():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    ap = argparse.ArgumentParser(prog="render_fit_target.py")
    ap.add_argument("--hair", required=True, help="hair file (.data, our frame)")
    ap.add_argument("--camera", required=True, help="camera JSON (perm camera)")
    ap.add_argument("--head", required=True, help="head OBJ (holdout occluder)")
    ap.add_argument("--out", required=True, help="output RGBA PNG")
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--radius", type=float, default=0.0004, help="strand radius, metres")
    ap.add_argument("--melanin", type=float, default=0.5)
    ap.add_argument("--threads", type=int, default=2)
    return ap.parse_args(argv)


def read_data(path):
    """(points (P, 3) float32, sizes (C,) int64) of a .data file; ValueError naming the file if malformed."""
    raw = open(path, "rb").read()
    if len(raw) < 4:
        raise ValueError(f"{path}: too short for a .data header")
    (count,) = struct.unpack_from("<i", raw, 0)
    if count <= 0 or count > 10_000_000:
        raise ValueError(f"{path}: strand count {count} outside [1, 1e7]")
    pos, pts, sizes = 4, [], []
    for i in range(count):
        if pos + 4 > len(raw):
            raise ValueError(f"{path}: truncated at strand {i}")
        (n,) = struct.unpack_from("<i", raw, pos)
        pos += 4
        if n < 0 or pos + 12 * n > len(raw):
            raise ValueError(f"{path}: strand {i}: point count {n} runs past the end of the file")
        pts.append(np.frombuffer(raw, np.float32, 3 * n, pos).reshape(n, 3))
        sizes.append(n)
        pos += 12 * n
    keep = [i for i, n in enumerate(sizes) if n >= 2]
    return np.concatenate([pts[i] for i in keep]).astype(np.float32), np.array([sizes[i] for i in keep], np.int64)


def read_camera(path):
    with open(path) as f:
        c = json.load(f)
    for key in ("width", "height", "fx", "fy", "cx", "cy", "rotation", "translation"):
        if key not in c:
            raise ValueError(f"{path}: field \"{key}\" missing (expected the explicit form `perm camera` writes)")
    W, H = int(c["width"]), int(c["height"])
    fx, fy, cx, cy = (float(c[k]) for k in ("fx", "fy", "cx", "cy"))
    if W < 1 or H < 1 or fx <= 0 or fy <= 0:
        raise ValueError(f"{path}: width, height, fx, fy must be positive")
    if abs(fx - fy) > 1e-3 * fx:
        raise ValueError(f"{path}: fields \"fx\", \"fy\": Blender cameras have square pixels (fx = fy), got {fx}, {fy}")
    R = np.array(c["rotation"], np.float64).reshape(3, 3)
    t = np.array(c["translation"], np.float64).reshape(3)
    return W, H, fx, cx, cy, R, t


def setup_camera(scene, W, H, fx, cx, cy, R, t):
    cam = bpy.data.objects.new("fit camera", bpy.data.cameras.new("fit camera"))
    S = max(W, H)
    cam.data.sensor_fit = "AUTO"
    cam.data.sensor_width = 36.0
    cam.data.lens = fx * 36.0 / S
    # Shift (in units of the larger side) moves the frustum: the principal point lands at W/2 - shift_x S
    # (u to the right) and H/2 + shift_y S (v down).
    cam.data.shift_x = (W / 2.0 - cx) / S
    cam.data.shift_y = (cy - H / 2.0) / S
    cam.data.clip_start = 0.01
    c2w = R.T
    centre = -c2w @ t
    m = mathutils.Matrix.Identity(4)
    for i in range(3):
        for j in range(3):
            m[i][j] = c2w[i, j]
        m[i][3] = centre[i]
    cam.matrix_world = m
    scene.collection.objects.link(cam)
    scene.camera = cam
    return cam, centre


def holdout_material():
    mat = bpy.data.materials.new("holdout")
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    hold = nt.nodes.new("ShaderNodeHoldout")
    nt.links.new(hold.outputs[0], out.inputs["Surface"])
    return mat


def main():
    args = parse_args()
    W, H, fx, cx, cy, R, t = read_camera(args.camera)
    points, sizes = read_data(args.hair)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    head = import_obj(args.head)
    head.data.materials.append(holdout_material())
    _, centre = setup_camera(scene, W, H, fx, cx, cy, R, t)
    # Key light beside the camera, fill and rim: strands read as strands (their shading follows direction).
    key = (centre[0] + 0.6, centre[1] * 0.8, centre[2] + 0.7)
    add_area_lights(scene, (("key", key, 60.0, 0.8), ("fill", (-1.0, -0.7, 0.3), 25.0, 1.2),
                            ("rim", (0.0, 1.1, 0.8), 40.0, 0.6)))
    hair = make_curves("target hair", points, sizes, args.radius)
    hair.data.materials.append(hair_material("target hair", melanin=args.melanin))
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = args.samples
    scene.cycles.use_denoising = False
    scene.render.threads_mode = "FIXED"
    scene.render.threads = max(1, args.threads)
    scene.render.film_transparent = True
    scene.render.resolution_x, scene.render.resolution_y = W, H
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGBA"
    scene.render.filepath = os.path.abspath(args.out)
    world = bpy.data.worlds.new("world")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.05, 0.05, 0.06, 1.0)
    scene.world = world
    bpy.ops.render.render(write_still=True)
    print(f"rendered {args.hair} ({len(sizes)} strands) -> {args.out} ({W}x{H}, {args.samples} samples)", flush=True)


if __name__ == "__main__":
    try:
        main()
    except Exception as e:  # a clear one-line error and a non-zero exit from headless Blender
        print(f"render_fit_target.py: error: {e}", file=sys.stderr, flush=True)
        sys.exit(1)
