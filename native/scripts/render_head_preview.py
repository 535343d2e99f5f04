"""Render a preview of the generated head with Blender Cycles (CPU, headless).

    blender -b -P native/scripts/render_head_preview.py -- --head assets/head/head.obj \
        --scalp assets/head/scalp.obj --out docs/images/head_preview.png [--samples 16] [--size 512]

3/4 front view, skin-coloured head, scalp region (scalp.obj, pushed out by 0.3 mm) tinted brown.
Works on Blender 3.4 (legacy OBJ importer) and 3.2+/4.x (wm.obj_import). Our frame is Blender's
(metres, +Z up, face toward -Y), so the OBJ is imported without axis conversion.
"""
import argparse
import math
import os
import sys

import bpy

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from render_common import add_area_lights, add_camera, import_obj, plain_material, setup_cycles  # noqa: E402


def parse_args():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    ap = argparse.ArgumentParser()
    ap.add_argument("--head", required=True)
    ap.add_argument("--scalp", default="")
    ap.add_argument("--out", required=True)
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--azimuth", type=float, default=35.0, help="degrees from the front, toward +X")
    return ap.parse_args(argv)


def main():
    args = parse_args()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    head = import_obj(args.head)
    head.data.materials.append(plain_material("skin", (0.80, 0.60, 0.50), 0.55))
    if args.scalp:
        scalp = import_obj(args.scalp)
        scalp.data.materials.append(plain_material("scalp", (0.25, 0.12, 0.06), 0.7))
        mod = scalp.modifiers.new("offset", "DISPLACE")
        mod.strength = 0.0003
        mod.mid_level = 0.0

    az = math.radians(args.azimuth)
    dist = 0.75
    target = (0.0, -0.01, 0.0)
    add_camera(scene, (target[0] + dist * math.sin(az), target[1] - dist * math.cos(az), target[2] + 0.12), target)
    add_area_lights(scene, (("key", (0.6, -0.8, 0.8), 25.0, 0.6), ("fill", (-0.9, -0.5, 0.2), 8.0, 1.0),
                            ("rim", (0.0, 0.9, 0.6), 15.0, 0.5)))
    setup_cycles(scene, args.samples, args.size, args.size, background=(0.05, 0.06, 0.08))
    scene.render.filepath = args.out
    bpy.ops.render.render(write_still=True)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
