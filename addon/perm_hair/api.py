"""The add-on's headless Python API (works with ``blender -b``; no UI needed).

    from perm_hair import api
    hair = api.generate(seed_theta=3, seed_beta=5, roots=10000)   # head + attached Perm hair Curves object
    api.randomize(hair, theta=True, beta=False, seed=7)
    api.transfer_curls(hair, other)                                # hair takes other's β (curls)
    mid = api.interpolate(hair, other, 0.5, mode="both")           # a new object between the two
    api.export(hair, "/tmp/hair.ply")        # .data .hair .ply .obj .bin .npy .npz .usda (native), .abc (4.2+)
    obj, note = api.import_hair("groom.usda", surface=head)        # any of those: a Curves object on the head
    api.render("/tmp/hair.png", samples=16, size=512)             # Cycles CPU still of the scene

Objects are bpy.types.Object; all positions are metres in the head's object space (Blender frame).
Errors are ValueError / RuntimeError naming the field or file.
"""
import math
import os

import bpy
import numpy as np

from . import curves, hair, scene
from .core import edits, native
from .core.params import HairParams


def _params(**kw):
    p = HairParams()
    for k, v in kw.items():
        if not hasattr(p, k):
            raise ValueError("generate: unknown parameter %r" % k)
        setattr(p, k, v)
    return p.validate()


def generate(surface=None, name="Perm Hair", **params):
    """A new Perm hair object (HairParams fields as keywords: seed_theta, seed_beta, truncation, roots,
    points, radius, theta_sliders, beta_sliders, model_path, smooth_k...). surface: a head mesh object (ours, or
    any head or character mesh: registered onto ours and cached), or None for our head (imported, or reused
    when the scene already has one). The new hair becomes the selected, active object."""
    p = _params(**params)
    if surface is None:
        surface = next((o for o in bpy.context.scene.objects if scene.is_our_head(o)), None)
    obj = hair.create(p, surface=surface, name=name)
    layer = bpy.context.view_layer  # the new hair is the active object, as after Add Perm Hair (operators on it)
    for o in layer.objects:
        o.select_set(False)
    obj.select_set(True)
    layer.objects.active = obj
    return obj


def set_params(obj, **changes):
    """Change parameters of a Perm hair object and regenerate (returns the core Result with ms timings)."""
    p = hair.get_params(obj)
    for k, v in changes.items():
        if not hasattr(p, k):
            raise ValueError("set_params: unknown parameter %r" % k)
        setattr(p, k, v)
    res = hair.set_params(obj, p)
    from . import props
    props.params_to_props(obj, p)
    return res


def flush():
    """Apply the property changes still waiting for the panel's timer (interactive sessions). In background mode
    (``blender -b``) a property change takes effect at once and there is nothing to flush. Returns {object name:
    Result}."""
    from . import live
    return live.flush()


def randomize(obj, theta=True, beta=True, seed=None):
    """New seeds for θ and/or β (seed None: drawn from numpy's global generator)."""
    rng = np.random.default_rng(seed)
    ch = {}
    if theta:
        ch["seed_theta"] = int(rng.integers(0, 2 ** 31 - 1))
    if beta:
        ch["seed_beta"] = int(rng.integers(0, 2 ** 31 - 1))
    return set_params(obj, **ch)


def transfer_curls(target, source):
    """target keeps its θ (haircut, guide strands) and takes source's β (curls)."""
    for o, what in ((target, "target"), (source, "source")):
        if not hair.is_perm_hair(o):
            raise ValueError("transfer_curls: the %s %r is not a Perm hair object" % (what, getattr(o, "name", o)))
    tt, tb, _ = hair.get_latents(target)
    _, sb, _ = hair.get_latents(source)
    _, be = edits.transfer_curls(tt, tb, sb)
    return hair.regenerate(target, beta=be, origin="transfer")  # the curls become the base; θ and its sliders stay


def interpolate(a, b, t, mode="both", name=None):
    """A new Perm hair object with latents between a's and b's (linear in W+); a's other parameters."""
    for o in (a, b):
        if not hair.is_perm_hair(o):
            raise ValueError("interpolate: %r is not a Perm hair object" % getattr(o, "name", o))
    ta, ba, _ = hair.get_latents(a)
    tb, bb, _ = hair.get_latents(b)
    th, be = edits.interpolate((ta, ba), (tb, bb), t, mode)
    surface = a.data.surface
    obj = hair.create(hair.get_params(a), surface=surface, name=name or "%s x %s" % (a.name, b.name),
                      theta=th, beta=be, origin="interpolation")
    return obj


def interpolate_keyframed(a, b, frames, mode="both", name=None):
    """A new object that moves from a (frame start) to b (frame start + frames): its 'perm_interp_t' is
    keyframed and a frame-change handler regenerates it."""
    obj = interpolate(a, b, 0.0, mode, name)
    ta, ba, _ = hair.get_latents(a)
    tb, bb, _ = hair.get_latents(b)
    obj["perm_interp_a"] = np.concatenate([ta.ravel(), ba.ravel()]).tolist()
    obj["perm_interp_b"] = np.concatenate([tb.ravel(), bb.ravel()]).tolist()
    obj["perm_interp_mode"] = mode
    obj["perm_interp_t"] = 0.0
    f0 = bpy.context.scene.frame_start
    obj.keyframe_insert('["perm_interp_t"]', frame=f0)
    obj["perm_interp_t"] = 1.0
    obj.keyframe_insert('["perm_interp_t"]', frame=f0 + int(frames))
    obj["perm_interp_t"] = 0.0
    return obj


def _interp_frame(scene_, depsgraph=None):
    for obj in scene_.objects:
        if not hair.is_perm_hair(obj) or "perm_interp_a" not in obj:
            continue
        t = float(obj.get("perm_interp_t", 0.0))
        if obj.animation_data and obj.animation_data.action:
            fc = obj.animation_data.action.fcurves.find('["perm_interp_t"]')
            if fc is not None:
                t = float(fc.evaluate(scene_.frame_current))
        s = [int(x) for x in obj["perm_shapes"]]
        n = s[0] * s[1]
        A = np.asarray(obj["perm_interp_a"].to_list(), np.float32)
        B = np.asarray(obj["perm_interp_b"].to_list(), np.float32)
        th, be = edits.interpolate((A[:n].reshape(s[0], s[1]), A[n:].reshape(s[2], s[3])),
                                   (B[:n].reshape(s[0], s[1]), B[n:].reshape(s[2], s[3])), t,
                                   obj["perm_interp_mode"])
        hair.regenerate(obj, theta=th, beta=be, origin="interpolation")


def strands_of(obj):
    """perm.Strands of the object's current points (object space, metres)."""
    perm = native.load()
    pts = curves.get_positions(obj)
    sizes = curves.get_sizes(obj)
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int32)
    return perm.Strands(np.ascontiguousarray(pts), offsets)


# Hair files perm reads and writes (docs/FORMATS.md); .usd is read when it is a text layer.
HAIR_EXTENSIONS = (".data", ".hair", ".ply", ".obj", ".bin", ".npy", ".npz", ".usda")
IMPORT_EXTENSIONS = HAIR_EXTENSIONS + (".usd",)
UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
ON_SURFACE = 0.005  # m: roots this close to a mesh (median) are on it, and the hair is attached


def import_hair(path, surface=None, name=None, units="auto", frame="blender", points_per_strand=0,
                radius=0.0004, collection=None):
    """A hair Curves object of the strands in a hair file (any of IMPORT_EXTENSIONS). Returns (obj, note).

    units: "auto" (the file's own where it says them, .usda; else metres), or "m" / "cm" / "mm" for files that
    do not say. frame: the file's frame ("blender": +Z up, face -Y; "perm": the official Y-up; "usc").
    points_per_strand: for vertex-only .ply and (M, 3) .npy. Strands with < 2 points or NaN are dropped (the note
    says how many). `surface` (a mesh object, e.g. the head): when the roots lie on it (median distance within
    5 mm), the hair is attached to it (parented, Deform Curves on Surface, UVs in its "perm_scalp" map); else it
    is placed in world space and the note says why. Nothing in the scene changes when the file is refused."""
    perm = native.require()
    ext = os.path.splitext(path)[1].lower()
    if ext not in IMPORT_EXTENSIONS:
        raise ValueError("import: %s: unknown extension %r (expected %s)" % (path, ext, ", ".join(IMPORT_EXTENSIONS)))
    if units not in ("auto",) + tuple(UNITS):
        raise ValueError("import: units %r (expected auto, m, cm or mm)" % (units,))
    if units != "auto" and frame == "perm":
        raise ValueError("import: the perm frame is in centimetres already: leave units on auto")
    if not os.path.isfile(path):
        raise ValueError("import: %s: no such file" % path)
    strands, info = perm.io.read_hair(path, points_per_strand=int(points_per_strand), info=True)
    notes = []
    if units != "auto":
        if info.get("meters_per_unit_authored"):
            raise ValueError("import: %s says its units (metersPerUnit %g): leave units on auto"
                             % (path, info["meters_per_unit"]))
        if UNITS[units] != 1.0:
            s = strands.copy()
            s.points[:] *= UNITS[units]
            strands = s
    if frame != "blender":
        strands = perm.io.convert_frame(strands, frame, "blender")
    # Drop strands Curves cannot hold or draw (< 2 points, NaN / inf); zero-length ones (a model's "no hair"
    # texels collapsed on their roots) are kept, so that a round trip keeps the strand count.
    pts = np.asarray(strands.points, np.float32)
    sizes = np.diff(np.asarray(strands.offsets, np.int64))
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    bad_point = ~np.isfinite(pts).all(axis=1)
    bad = sizes < 2
    if len(pts):
        nonempty = sizes > 0
        bad[nonempty] |= np.add.reduceat(bad_point, starts[nonempty]) > 0
    if bad.any():
        notes.append("%d of %d strands dropped (%d with < 2 points, %d with NaN / inf)" % (
            int(bad.sum()), len(sizes), int((sizes < 2).sum()), int(bad.sum() - (sizes < 2).sum())))
        keep = np.repeat(~bad, sizes)
        pts, sizes = pts[keep], sizes[~bad]
    if len(sizes) == 0:
        raise ValueError("import: %s: no strand with 2 or more finite points" % path)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    roots = pts[starts]
    attach_to = None
    if surface is not None:
        if surface.type != "MESH":
            notes.append("not attached: %r is a %s, not a mesh" % (surface.name, surface.type))
        elif scene.UV_MAP not in surface.data.uv_layers:
            notes.append("not attached: %r has no %r UV map (Add Perm Hair on it first)" % (surface.name, scene.UV_MAP))
        else:
            inv = np.array(surface.matrix_world.inverted(), np.float64)
            local = (roots @ inv[:3, :3].T + inv[:3, 3]).astype(np.float32)
            probe = local[np.linspace(0, len(local) - 1, min(len(local), 2000)).astype(np.int64)]
            med = float(np.median(_distances_to(surface, probe)))
            if med <= ON_SURFACE:
                attach_to = surface
                pts = (pts @ inv[:3, :3].T + inv[:3, 3]).astype(np.float32)
                roots = local
            else:
                notes.append("not attached: the roots are %.1f mm from %r (median; attached within %.0f mm): "
                             "check units and frame" % (1e3 * med, surface.name, 1e3 * ON_SURFACE))
    obj = curves.make_curves(name or os.path.splitext(os.path.basename(path))[0], pts, sizes, radius, collection)
    try:
        if attach_to is not None:
            curves.attach(obj, attach_to, scene.UV_MAP, scene.root_uvs(attach_to, roots))
            notes.append("attached to %r" % attach_to.name)
        curves.set_material(obj, curves.hair_material())
        obj["perm_source"] = os.path.abspath(path)
        obj["perm_source_info"] = "%s, %s%s" % (info.get("dialect") or ext[1:],
                                                 "units %s" % units if units != "auto" else "metres",
                                                 ", frame %s" % frame if frame != "blender" else "")
    except Exception:
        data = obj.data
        bpy.data.objects.remove(obj)
        if data is not None and data.users == 0:
            (bpy.data.hair_curves if hasattr(bpy.data, "hair_curves") else bpy.data.curves).remove(data)
        raise
    return obj, "; ".join(notes)


def _distances_to(surface, points):
    """Distance (N,) of points (surface object space) to the surface mesh (mathutils BVH)."""
    from mathutils.bvhtree import BVHTree
    deps = bpy.context.evaluated_depsgraph_get()
    bvh = BVHTree.FromObject(surface, deps)
    out = np.empty(len(points), np.float64)
    for i, p in enumerate(points.tolist()):
        hit = bvh.find_nearest(p)
        out[i] = hit[3] if hit[0] is not None else np.inf
    return out


def export(obj, path):
    """Write the hair: .data / .hair / .ply / .obj / .bin / .npy / .npz / .usda with perm's writers (atomic:
    the file there survives a failed write), .abc with Blender's exporter (4.2+)."""
    ext = os.path.splitext(path)[1].lower()
    if ext in HAIR_EXTENSIONS:
        native.require().io.write_hair(path, strands_of(obj))
        return path
    if ext == ".abc":
        if bpy.app.version < (4, 2, 0) or not hasattr(bpy.ops.wm, "alembic_export"):
            raise RuntimeError("Alembic export of hair Curves needs Blender 4.2+ built with Alembic "
                               "(this is %s%s)" % (bpy.app.version_string,
                                                    "" if hasattr(bpy.ops.wm, "alembic_export") else ", without Alembic"))
        vl = bpy.context.view_layer
        for o in vl.objects:
            o.select_set(o is obj)
        bpy.ops.wm.alembic_export(filepath=path, selected=True)
        return path
    raise ValueError("export: %s: unknown extension %r (expected %s or .abc)" % (path, ext, ", ".join(HAIR_EXTENSIONS)))


def _look_at(obj, target):
    from mathutils import Vector
    d = Vector(target) - obj.location
    obj.rotation_euler = d.to_track_quat("-Z", "Y").to_euler()


def render(path, samples=16, size=512, camera=None, background=(0.05, 0.05, 0.06)):
    """A Cycles CPU still of the scene, from the front-left of our head unless the scene has a camera (or one is
    given); a scene without lights gets three area lights around the head."""
    sc = bpy.context.scene
    if camera is None and sc.camera is None:
        cam = bpy.data.objects.new("Perm Camera", bpy.data.cameras.new("Perm Camera"))
        cam.data.lens = 85
        cam.location = (-0.55, -1.05, 0.12)
        sc.collection.objects.link(cam)
        _look_at(cam, (0.0, 0.0, 0.0))
        sc.camera = cam
    elif camera is not None:
        sc.camera = camera
    # Three area lights around our head, unless the scene is lit already (the user's own rig is kept).
    if not any(o.type == "LIGHT" for o in sc.objects):
        for loc, power in (((-1.0, -1.2, 1.2), 120.0), ((1.2, -0.6, 0.6), 50.0), ((0.3, 1.2, 1.0), 80.0)):
            light = bpy.data.objects.new("Perm Light", bpy.data.lights.new("Perm Light", "AREA"))
            light.data.energy = power
            light.data.size = 1.0
            light.location = loc
            _look_at(light, (0.0, 0.0, 0.0))
            sc.collection.objects.link(light)
    sc.render.engine = "CYCLES"
    sc.cycles.device = "CPU"
    sc.cycles.samples = int(samples)
    sc.cycles.use_denoising = False
    sc.render.resolution_x = sc.render.resolution_y = int(size)
    sc.render.resolution_percentage = 100
    if sc.world is None:
        sc.world = bpy.data.worlds.new("Perm World")
    sc.world.color = background
    if sc.world.use_nodes and "Background" in sc.world.node_tree.nodes:
        sc.world.node_tree.nodes["Background"].inputs[0].default_value = (*background, 1.0)
    sc.render.filepath = path
    sc.render.image_settings.file_format = "PNG"
    bpy.ops.render.render(write_still=True)
    return path


def save_blend(path):
    bpy.ops.wm.save_as_mainfile(filepath=path, check_existing=False, copy=True)
    return path


def follow_surfaces(turn_off=False):
    """Hair on a head that deforms (an armature, shape keys added later) follows it: its Deform Curves on
    Surface modifier is switched on. turn_off: also off where the head cannot deform (the same geometry,
    ~0.3 s less per evaluation; files saved before the switch existed)."""
    for obj in bpy.data.objects:
        if obj.type != "CURVES" or not hair.is_perm_hair(obj) or curves.deform_modifier(obj) is None:
            continue
        deforms = curves.surface_deforms(obj.data.surface)
        if deforms and not curves.follows(obj):
            curves.set_follow(obj, True)
        elif turn_off and not deforms and curves.follows(obj):
            curves.set_follow(obj, False)


@bpy.app.handlers.persistent
def _follow_persistent(scene_=None, depsgraph=None):
    try:
        follow_surfaces()
    except (ReferenceError, AttributeError):  # objects being removed mid-update
        pass


@bpy.app.handlers.persistent
def _follow_on_load(_dummy=None):
    follow_surfaces(turn_off=True)


def register_handlers():
    if _interp_frame_persistent not in bpy.app.handlers.frame_change_post:
        bpy.app.handlers.frame_change_post.append(_interp_frame_persistent)
    if _follow_persistent not in bpy.app.handlers.depsgraph_update_pre:
        bpy.app.handlers.depsgraph_update_pre.append(_follow_persistent)
    if _follow_on_load not in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.append(_follow_on_load)


def unregister_handlers():
    if _interp_frame_persistent in bpy.app.handlers.frame_change_post:
        bpy.app.handlers.frame_change_post.remove(_interp_frame_persistent)
    if _follow_persistent in bpy.app.handlers.depsgraph_update_pre:
        bpy.app.handlers.depsgraph_update_pre.remove(_follow_persistent)
    if _follow_on_load in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(_follow_on_load)


@bpy.app.handlers.persistent
def _interp_frame_persistent(scene_, depsgraph=None):
    try:
        _interp_frame(scene_, depsgraph)
    except (ValueError, RuntimeError) as err:
        print("Perm Hair: interpolation frame:", err)
