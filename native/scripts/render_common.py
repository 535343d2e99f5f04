"""Scene pieces shared by the Cycles render scripts (run inside Blender; our frame = Blender's)."""
import mathutils
import bpy


def import_obj(path):
    """Import an OBJ in our frame (no axis conversion) with smooth shading; returns the object."""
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


def plain_material(name, rgb, roughness=0.5):
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    bsdf = mat.node_tree.nodes["Principled BSDF"]
    bsdf.inputs["Base Color"].default_value = (*rgb, 1.0)
    bsdf.inputs["Roughness"].default_value = roughness
    return mat


def look_at(obj, target):
    obj.rotation_euler = (mathutils.Vector(target) - obj.location).to_track_quat("-Z", "Y").to_euler()


def add_camera(scene, location, target, lens=85):
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    cam.data.lens = lens
    cam.location = location
    look_at(cam, target)
    scene.collection.objects.link(cam)
    scene.camera = cam
    return cam


def add_area_lights(scene, lights):
    """lights: (name, location, energy W, size m), each aimed at the origin."""
    for name, loc, energy, size in lights:
        data = bpy.data.lights.new(name, "AREA")
        data.energy = energy
        data.size = size
        light = bpy.data.objects.new(name, data)
        light.location = loc
        look_at(light, (0.0, 0.0, 0.0))
        scene.collection.objects.link(light)


def setup_cycles(scene, samples, width, height, background=(0.06, 0.07, 0.09)):
    """Cycles on the CPU without denoising (3.4 headless has no OIDN build), PNG output, a plain world."""
    world = bpy.data.worlds.new("world")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (*background, 1.0)
    scene.world = world
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = samples
    scene.cycles.use_denoising = False
    scene.render.resolution_x = width
    scene.render.resolution_y = height
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
