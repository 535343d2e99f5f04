"""Render a preview of the generated head with Blender Cycles (CPU, headless).

    blender -b -P native/scripts/render_head_preview.py -- --head assets/head/head.obj \
        --scalp assets/head/scalp.obj --out docs/images/head_preview.png [--samples 16] [--size 512]

3/4 front view, skin-coloured head, scalp region (scalp.obj, pushed out by 0.3 mm) tinted brown.
Works on Blender 3.4 (legacy OBJ importer) and 3.2+/4.x (wm.obj_import). Our frame is Blender's
(metres, +Z up, face toward -Y), so the OBJ is imported without axis conversion.
"""
import argparse
import math
import sys

import bpy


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


def import_obj(path):
    before = set(bpy.data.objects)
    if hasattr(bpy.ops.wm, "obj_import"):
        bpy.ops.wm.obj_import(filepath=path, forward_axis="Y", up_axis="Z")
    else:
        bpy.ops.import_scene.obj(filepath=path, axis_forward="Y", axis_up="Z")
    new = [o for o in bpy.data.objects if o not in before]
    if not new:
        raise RuntimeError(f"{path}: OBJ import produced no object")
    obj = new[0]
    # Both importers map (forward=Y, up=Z) to the identity; reset anyway so the frame is exact.
    obj.rotation_euler = (0.0, 0.0, 0.0)
    for p in obj.data.polygons:
        p.use_smooth = True
    return obj


def material(name, rgb, roughness):
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    bsdf = mat.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = (*rgb, 1.0)
    bsdf.inputs["Roughness"].default_value = roughness
    return mat


def main():
    args = parse_args()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    head = import_obj(args.head)
    head.data.materials.append(material("skin", (0.80, 0.60, 0.50), 0.55))
    if args.scalp:
        scalp = import_obj(args.scalp)
        scalp.data.materials.append(material("scalp", (0.25, 0.12, 0.06), 0.7))
        mod = scalp.modifiers.new("offset", "DISPLACE")
        mod.strength = 0.0003
        mod.mid_level = 0.0

    az = math.radians(args.azimuth)
    dist = 0.75
    cam_data = bpy.data.cameras.new("cam")
    cam_data.lens = 85
    cam = bpy.data.objects.new("cam", cam_data)
    scene.collection.objects.link(cam)
    target = (0.0, -0.01, 0.0)
    cam.location = (target[0] + dist * math.sin(az), target[1] - dist * math.cos(az), target[2] + 0.12)
    direction = [target[i] - cam.location[i] for i in range(3)]
    import mathutils
    cam.rotation_euler = mathutils.Vector(direction).to_track_quat("-Z", "Y").to_euler()
    scene.camera = cam

    for name, loc, energy, size in (("key", (0.6, -0.8, 0.8), 10.0, 0.6), ("fill", (-0.9, -0.5, 0.2), 4.0, 1.0),
                                    ("rim", (0.0, 0.9, 0.6), 8.0, 0.5)):
        light_data = bpy.data.lights.new(name, "AREA")
        light_data.energy = energy
        light_data.size = size
        light = bpy.data.objects.new(name, light_data)
        light.location = loc
        d = [-loc[i] for i in range(3)]
        light.rotation_euler = mathutils.Vector(d).to_track_quat("-Z", "Y").to_euler()
        scene.collection.objects.link(light)
    world = bpy.data.worlds.new("world")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.05, 0.06, 0.08, 1.0)
    scene.world = world

    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = args.samples
    scene.cycles.use_denoising = False
    scene.render.resolution_x = args.size
    scene.render.resolution_y = args.size
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    scene.render.filepath = args.out
    bpy.ops.render.render(write_still=True)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
