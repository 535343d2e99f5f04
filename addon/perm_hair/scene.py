"""Our head in the scene and where roots sit on it (bpy layer).

The head comes from ``assets/head/head.obj`` (Blender frame already: no axis conversion). Its uv is the
rescaled spherical scalp uv, injective on the scalp faces only (faces 0..scalp_triangle_count-1), so we add a
UV map ``perm_scalp`` where the non-scalp faces are moved to u + 2: there the scalp's uv is unique, as
"Deform Curves on Surface" needs. Objects we add carry ``obj["perm_head"] = 1``.
"""
import json
import os

import bpy
import numpy as np

UV_MAP = "perm_scalp"


def is_our_head(obj):
    return obj is not None and obj.type == "MESH" and bool(obj.get("perm_head", 0)) and UV_MAP in obj.data.uv_layers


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
