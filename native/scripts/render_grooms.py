"""Render hair files on our head with Blender Cycles (CPU, headless) into a contact sheet.

    blender -b -P native/scripts/render_grooms.py -- --head assets/head/head.obj \
        [--body body.obj] --out sheet.png [--columns 4] [--size 320] [--samples 16] \
        [--labels "a,b,..."] HAIR.data [HAIR.data ...]

Each hair file (USC/Perm .data: int32 count, then per strand int32 n + n*3 float32, our frame: metres,
+Z up, face toward -Y) becomes a hair Curves object with a Principled Hair BSDF and is rendered from a 3/4
view; the tiles are put side by side. Works on Blender 3.4 and 4.x (see addon/perm_hair/curves.py).
"""
import argparse
import math
import os
import struct
import sys
import tempfile

import bpy
import mathutils
import numpy as np

# The add-on's Curves writer (addon/perm_hair/curves.py): one implementation of both Blender routes.
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "addon"))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from perm_hair.curves import make_curves  # noqa: E402
from render_common import add_area_lights, add_camera, import_obj, plain_material, setup_cycles  # noqa: E402


def parse_args():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    ap = argparse.ArgumentParser()
    ap.add_argument("--head", required=True)
    ap.add_argument("--body", default="")
    ap.add_argument("--out", required=True)
    ap.add_argument("--columns", type=int, default=4)
    ap.add_argument("--size", type=int, default=320)
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--radius", type=float, default=0.00035, help="strand radius, metres")
    ap.add_argument("--melanin", default="", help="comma-separated melanin per file (0..1)")
    ap.add_argument("--azimuth", type=float, default=35.0)
    ap.add_argument("hair", nargs="+")
    return ap.parse_args(argv)


def read_data(path):
    raw = open(path, "rb").read()
    (count,) = struct.unpack_from("<i", raw, 0)
    pos, pts, sizes = 4, [], []
    for _ in range(count):
        (n,) = struct.unpack_from("<i", raw, pos)
        pos += 4
        pts.append(np.frombuffer(raw, np.float32, 3 * n, pos).reshape(n, 3))
        sizes.append(n)
        pos += 12 * n
    return np.concatenate(pts).astype(np.float32), np.array(sizes, np.int64)


def hair_material(melanin):
    mat = bpy.data.materials.new("hair")
    mat.use_nodes = True
    nt = mat.node_tree
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    bsdf = nt.nodes.new("ShaderNodeBsdfHairPrincipled")
    bsdf.parametrization = "MELANIN"
    bsdf.inputs["Melanin"].default_value = melanin
    bsdf.inputs["Roughness"].default_value = 0.3
    nt.links.new(bsdf.outputs[0], out.inputs["Surface"])
    return mat


def setup_scene(args):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    head = import_obj(args.head)
    head.data.materials.append(plain_material("skin", (0.80, 0.60, 0.50), 0.55))
    if args.body:
        body = import_obj(args.body)
        body.data.materials.append(plain_material("shirt", (0.25, 0.3, 0.38), 0.8))
    az = math.radians(args.azimuth)
    target = mathutils.Vector((0.0, 0.0, -0.06))
    add_camera(scene, target + mathutils.Vector((1.35 * math.sin(az), -1.35 * math.cos(az), 0.22)), target)
    add_area_lights(scene, (("key", (0.8, -1.0, 0.9), 60.0, 0.8), ("fill", (-1.1, -0.6, 0.2), 20.0, 1.2),
                            ("rim", (0.0, 1.1, 0.8), 40.0, 0.6)))
    setup_cycles(scene, args.samples, args.size, args.size)
    return scene


def main():
    args = parse_args()
    scene = setup_scene(args)
    melanin = [float(m) for m in args.melanin.split(",")] if args.melanin else []
    tiles = []
    tmp = tempfile.mkdtemp(prefix="perm_render_")
    for i, path in enumerate(args.hair):
        points, sizes = read_data(path)
        obj = make_curves(f"hair{i}", points, sizes, args.radius)
        m = melanin[i % len(melanin)] if melanin else [0.15, 0.5, 0.85, 0.3, 0.7][i % 5]
        obj.data.materials.append(hair_material(m))
        scene.render.filepath = os.path.join(tmp, f"tile{i}.png")
        bpy.ops.render.render(write_still=True)
        img = bpy.data.images.load(scene.render.filepath)
        px = np.array(img.pixels[:], np.float32).reshape(args.size, args.size, 4)
        tiles.append(px)
        bpy.data.images.remove(img)
        bpy.data.objects.remove(obj)
        print(f"rendered {path} ({len(sizes)} strands) [{i + 1}/{len(args.hair)}]", flush=True)
    cols = min(args.columns, len(tiles))
    rows = (len(tiles) + cols - 1) // cols
    sheet = np.zeros((rows * args.size, cols * args.size, 4), np.float32)
    sheet[..., 3] = 1
    for i, t in enumerate(tiles):
        r, c = i // cols, i % cols
        # Blender pixel rows start at the bottom: tile row r from the top sits at the sheet's upper rows.
        y0 = (rows - 1 - r) * args.size
        sheet[y0:y0 + args.size, c * args.size:(c + 1) * args.size] = t
    out = bpy.data.images.new("sheet", cols * args.size, rows * args.size, alpha=True)
    out.pixels.foreach_set(sheet.ravel())
    out.filepath_raw = args.out
    out.file_format = "PNG"
    out.save()
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
