"""The heads in the scene and where roots sit on them (bpy layer): ours, or any mesh the user selects.

The head comes from ``assets/head/head.obj`` (Blender frame already: no axis conversion). Its uv is the
rescaled spherical scalp uv, injective on the scalp faces only (faces 0..scalp_triangle_count-1), so we add a
UV map ``perm_scalp`` where the non-scalp faces are moved to u + 2: there the scalp's uv is unique, as
"Deform Curves on Surface" needs. Objects we add carry ``obj["perm_head"] = 1``.

Any other mesh becomes a head through core.heads.register (our head registered onto it, cached by a hash of
the mesh): its triangles in object space, the faces of a vertex group "Head" as the skin to fit (optional, for
characters), and of a vertex group "Scalp" as where hair grows (optional, else the scalp found). It gets a
``perm_scalp`` UV map too: every vertex's uv is our scalp's uv at the place it maps to on our head (injective
over the scalp), faces off the scalp moved to u + 2; ``obj["perm_head_key"]`` names its registration.
"""
import json
import os

import bpy
from mathutils import Vector
import numpy as np

UV_MAP = "perm_scalp"


def is_our_head(obj):
    return obj is not None and obj.type == "MESH" and bool(obj.get("perm_head", 0)) and UV_MAP in obj.data.uv_layers


def is_head(obj):
    """Our head, or a mesh registered as a head (it has a registration key and the scalp UV map)."""
    return is_our_head(obj) or (obj is not None and obj.type == "MESH" and bool(obj.get("perm_head_key")) and
                                UV_MAP in obj.data.uv_layers)


def head_of(obj):
    """The core.heads head of a surface object (ours when it is our head). A registration missing from the cache
    (a file from another machine) is made again from the mesh."""
    from .core import heads
    if is_our_head(obj):
        return heads.ours()
    try:
        return heads.get(obj.get("perm_head_key"))
    except KeyError:
        return make_head(obj)


def _triangles(obj):
    """(vertices (V, 3) float32 object space, triangles (T, 3) int32, their polygons (T,) int32)."""
    mesh = obj.data
    mesh.calc_loop_triangles()
    nt = len(mesh.loop_triangles)
    tri = np.empty(nt * 3, np.int32)
    poly = np.empty(nt, np.int32)
    mesh.loop_triangles.foreach_get("vertices", tri)
    mesh.loop_triangles.foreach_get("polygon_index", poly)
    co = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    return co.reshape(-1, 3), tri.reshape(-1, 3), poly


def _group_triangles(obj, name, tri):
    """(T,) uint8: triangles whose three vertices are in vertex group `name` with weight >= 0.5; None without it."""
    group = obj.vertex_groups.get(name)
    if group is None:
        return None
    inside = np.zeros(len(obj.data.vertices), bool)
    for v in obj.data.vertices:
        for g in v.groups:
            if g.group == group.index and g.weight >= 0.5:
                inside[v.index] = True
    return inside[tri].all(1).astype(np.uint8)


def _scene_direction(obj, world):
    """A world direction in the object's space, unit length (None when the object's transform is degenerate)."""
    d = np.array((obj.matrix_world.to_3x3().inverted_safe() @ Vector(world))[:], np.float64)
    n = np.linalg.norm(d)
    return d / n if n > 0 else None


def up_axis(obj):
    """The scene's up (+Z world) in the object's space, as the registration's up hint: "z" or "y" when it is
    that axis (within 25 degrees; an imported Y-up mesh under a 90-degree object rotation gives "y"), else
    "auto" (the registration tries both)."""
    up = _scene_direction(obj, (0.0, 0.0, 1.0))
    if up is not None and up[2] > 0.9:
        return "z"
    if up is not None and up[1] > 0.9:
        return "y"
    return "auto"


def facing(obj):
    """Blender's front (characters look along -Y world, the front view) in the object's space: the registration
    prefers it among orientations that fit nearly as well (a head's shape alone can mislead it: Suzanne's ears
    fit our head's front and back)."""
    d = _scene_direction(obj, (0.0, -1.0, 0.0))
    return None if d is None else d.astype(np.float32)


class HeadInputs:
    """What registering a mesh object needs, read on the main thread: vertices (V, 3) float32 object space,
    triangles (T, 3) int32, their polygons (T,), skin / scalp triangle masks (T,) uint8 or None."""

    def __init__(self, obj):
        if obj is None or obj.type != "MESH":
            raise ValueError("Perm hair grows on a mesh: %r is not one" % getattr(obj, "name", obj))
        self.name = obj.name
        self.co, self.tri, self.poly = _triangles(obj)
        if len(self.tri) == 0:
            raise ValueError("%s: the mesh has no faces" % obj.name)
        self.up = up_axis(obj)
        self.facing = facing(obj)
        self.skin = _group_triangles(obj, "Head", self.tri)
        self.scalp = _group_triangles(obj, "Scalp", self.tri)
        if self.scalp is not None and not self.scalp.any():
            raise ValueError("%s: the vertex group 'Scalp' holds no whole face (weights >= 0.5)" % obj.name)

    def cached(self):
        """The core.heads head when this mesh was registered before (memory or disk), else None."""
        from .core import heads
        return heads.find(self.co, self.tri, skin_faces=self.skin, scalp_faces=self.scalp, up=self.up,
                          facing=self.facing)

    def register(self, progress=None):
        """Fit (or load) the registration: bpy-free, safe in a worker thread. progress(stage, done) -> bool."""
        from .core import heads
        return heads.register(self.co, self.tri, skin_faces=self.skin, scalp_faces=self.scalp, progress=progress,
                              up=self.up, facing=self.facing)


def attach_head(obj, h, inputs):
    """Give the mesh object its perm_scalp UV map and registration key (main thread, after register())."""
    if obj.get("perm_head_key") != h.key or UV_MAP not in obj.data.uv_layers:
        _add_scalp_uv(obj, h, inputs.co, inputs.tri, inputs.poly)
        obj["perm_head_key"] = h.key
    return h


def make_head(obj, progress=None):
    """Register our head onto the mesh object `obj` (cached) and give it the perm_scalp UV map. Returns the
    core.heads head; ValueError / RuntimeError say what is wrong (no head, an empty Scalp group)."""
    inputs = HeadInputs(obj)
    return attach_head(obj, inputs.register(progress), inputs)


def _add_scalp_uv(obj, h, co, tri, poly):
    perm = native_module()
    templ = heads_template()
    uvw = templ.cartesian_to_spherical(h.user.template_roots(co))
    uv = perm.scalp.rescale_uv(np.ascontiguousarray(uvw[:, :2]), templ.scalp_bounds)
    scalp_tri = np.asarray(h.user.scalp_faces, bool)
    mesh = obj.data
    scalp_poly = np.zeros(len(mesh.polygons), bool)
    scalp_poly[poly[scalp_tri]] = True
    loop_v = np.empty(len(mesh.loops), np.int32)
    mesh.loops.foreach_get("vertex_index", loop_v)
    starts = np.empty(len(mesh.polygons), np.int32)
    totals = np.empty(len(mesh.polygons), np.int32)
    mesh.polygons.foreach_get("loop_start", starts)
    mesh.polygons.foreach_get("loop_total", totals)
    loop_uv = uv[loop_v].copy()
    off = np.zeros(len(mesh.loops), bool)
    for i in np.flatnonzero(~scalp_poly):
        off[starts[i]:starts[i] + totals[i]] = True
    loop_uv[off, 0] += 2.0
    layer = mesh.uv_layers.get(UV_MAP) or mesh.uv_layers.new(name=UV_MAP)
    layer.data.foreach_set("uv", loop_uv.astype(np.float32).ravel())


def native_module():
    from .core import native
    return native.load()


def heads_template():
    from .core import heads
    return heads.ours().head


def import_head(head_dir, collection=None, name="Perm Head"):
    """The head mesh object (added to `collection` or the scene), smooth shaded, with the perm_scalp UV map."""
    path = os.path.join(head_dir, "head.obj")
    if not os.path.isfile(path):
        raise RuntimeError("%s: our head mesh is missing" % path)
    with open(os.path.join(head_dir, "head.json")) as f:
        scalp_faces = int(json.load(f)["scalp_triangle_count"])
    before = set(bpy.data.objects)
    view_layer = bpy.context.view_layer
    active = view_layer.objects.active
    selected = [o for o in view_layer.objects if o.select_get()]
    if hasattr(bpy.ops.wm, "obj_import"):
        bpy.ops.wm.obj_import(filepath=path, forward_axis="Y", up_axis="Z")
    else:
        bpy.ops.import_scene.obj(filepath=path, axis_forward="Y", axis_up="Z")
    new = [o for o in bpy.data.objects if o not in before and o.type == "MESH"]
    if len(new) != 1:
        raise RuntimeError("%s: expected one mesh from the OBJ import, got %d" % (path, len(new)))
    head = new[0]
    head.name = name
    if collection is not None and collection not in head.users_collection:
        for c in list(head.users_collection):
            c.objects.unlink(head)
        collection.objects.link(head)
    mesh = head.data
    if not mesh.uv_layers:
        raise RuntimeError("%s: the head has no uv" % path)
    n_loops = len(mesh.loops)
    uv = np.empty(n_loops * 2, np.float32)
    mesh.uv_layers[0].data.foreach_get("uv", uv)
    uv = uv.reshape(-1, 2)
    starts = np.empty(len(mesh.polygons), np.int32)
    totals = np.empty(len(mesh.polygons), np.int32)
    mesh.polygons.foreach_get("loop_start", starts)
    mesh.polygons.foreach_get("loop_total", totals)
    off_scalp = np.zeros(n_loops, bool)
    for s, t in zip(starts[scalp_faces:], totals[scalp_faces:]):
        off_scalp[s:s + t] = True
    uv[off_scalp, 0] += 2.0
    layer = mesh.uv_layers.new(name=UV_MAP)
    layer.data.foreach_set("uv", uv.ravel())
    mesh.uv_layers.active = layer
    for p in mesh.polygons:
        p.use_smooth = True
    head["perm_head"] = 1
    head["perm_scalp_faces"] = scalp_faces
    # The import selects the head and makes it active; give the user's selection back.
    for o in view_layer.objects:
        o.select_set(o in selected)
    if active is not None and active.name in view_layer.objects:
        view_layer.objects.active = active
    return head


def root_uvs(surface, roots, uv_map=UV_MAP):
    """uv (N, 2) float32 of points `roots` (N, 3) (surface object space) in the surface's `uv_map`:
    closest triangle (mathutils BVH), barycentric weights, interpolated loop uvs."""
    from mathutils.bvhtree import BVHTree

    mesh = surface.data
    mesh.calc_loop_triangles()
    nt = len(mesh.loop_triangles)
    tri_v = np.empty(nt * 3, np.int32)
    tri_l = np.empty(nt * 3, np.int32)
    tri_p = np.empty(nt, np.int32)
    mesh.loop_triangles.foreach_get("vertices", tri_v)
    mesh.loop_triangles.foreach_get("loops", tri_l)
    mesh.loop_triangles.foreach_get("polygon_index", tri_p)
    co = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    uv = np.empty(len(mesh.loops) * 2, np.float32)
    mesh.uv_layers[uv_map].data.foreach_get("uv", uv)
    uv = uv.reshape(-1, 2)
    tri_v = tri_v.reshape(-1, 3)
    tri_l = tri_l.reshape(-1, 3)
    bvh = BVHTree.FromPolygons(co.tolist(), tri_v.tolist(), all_triangles=True)
    roots = np.asarray(roots, np.float32).reshape(-1, 3)
    face = np.empty(len(roots), np.int64)
    q = np.empty((len(roots), 3), np.float64)
    for i, r in enumerate(roots.tolist()):
        hit = bvh.find_nearest(r)
        if hit[2] is None:
            raise RuntimeError("root_uvs: root %d found no triangle on %r" % (i, surface.name))
        q[i] = hit[0]
        face[i] = hit[2]
    a, b, c = (co[tri_v[face, k]].astype(np.float64) for k in range(3))
    v0, v1, v2 = b - a, c - a, q - a
    d00 = (v0 * v0).sum(1); d01 = (v0 * v1).sum(1); d11 = (v1 * v1).sum(1)
    d20 = (v2 * v0).sum(1); d21 = (v2 * v1).sum(1)
    den = np.where(np.abs(d00 * d11 - d01 * d01) > 1e-30, d00 * d11 - d01 * d01, 1e-30)
    wb = (d11 * d20 - d01 * d21) / den
    wc = (d00 * d21 - d01 * d20) / den
    wa = 1.0 - wb - wc
    out = (wa[:, None] * uv[tri_l[face, 0]] + wb[:, None] * uv[tri_l[face, 1]] + wc[:, None] * uv[tri_l[face, 2]])
    return out.astype(np.float32)
