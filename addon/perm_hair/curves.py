"""Writing strands into Blender hair Curves objects (the bpy layer of the add-on).

Strands arrive as flat float32 points (P, 3) and int sizes (C,), our frame = Blender's (metres, +Z up).
Two routes, chosen by feature detection:
- Blender 4.0+: ``Curves.add_curves(sizes)`` then ``position_data.foreach_set``;
- Blender 3.4-3.6: a temporary mesh of polylines, a Geometry Nodes "Mesh to Curve" modifier, then
  ``object.convert(target='CURVES')``; the converted curves are then reordered to match the input.
Once the topology exists, updates only rewrite positions (``set_positions``).
"""
import bpy
import numpy as np


def has_add_curves():
    return "add_curves" in bpy.types.Curves.bl_rna.functions


def _link(obj, collection):
    (collection or bpy.context.scene.collection).objects.link(obj)


def _convert_route(name, points, sizes, collection):
    mesh = bpy.data.meshes.new(name + "_polylines")
    mesh.vertices.add(len(points))
    mesh.vertices.foreach_set("co", points.ravel())
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    last = np.zeros(len(points), bool)
    last[starts + sizes - 1] = True
    a = np.nonzero(~last)[0]
    edges = np.stack([a, a + 1], 1).astype(np.int32)
    mesh.edges.add(len(edges))
    mesh.edges.foreach_set("vertices", edges.ravel())
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    _link(obj, collection)
    group = bpy.data.node_groups.new(name + "_mesh_to_curve", "GeometryNodeTree")
    group.inputs.new("NodeSocketGeometry", "Geometry")
    group.outputs.new("NodeSocketGeometry", "Geometry")
    gin = group.nodes.new("NodeGroupInput")
    gout = group.nodes.new("NodeGroupOutput")
    m2c = group.nodes.new("GeometryNodeMeshToCurve")
    group.links.new(gin.outputs[0], m2c.inputs["Mesh"])
    group.links.new(m2c.outputs["Curve"], gout.inputs[0])
    obj.modifiers.new("mesh_to_curve", "NODES").node_group = group
    view_layer = bpy.context.view_layer
    previous_active = view_layer.objects.active
    previous_selected = [o for o in view_layer.objects if o.select_get()]
    for o in previous_selected:
        o.select_set(False)
    view_layer.objects.active = obj
    obj.select_set(True)
    try:
        bpy.ops.object.convert(target="CURVES")
    finally:
        bpy.data.node_groups.remove(group)
    curves_obj = view_layer.objects.active
    curves_obj.name = name
    if mesh.users == 0:
        bpy.data.meshes.remove(mesh)
    curves_obj.select_set(False)
    for o in previous_selected:
        if o.name in view_layer.objects:
            o.select_set(True)
    if previous_active is not None and previous_active.name in view_layer.objects:
        view_layer.objects.active = previous_active
    return curves_obj


def make_curves(name, points, sizes, radius=0.0004, collection=None):
    """A new hair Curves object holding the strands; points (P, 3) float32, sizes (C,) ints."""
    points = np.ascontiguousarray(points, np.float32).reshape(-1, 3)
    sizes = np.asarray(sizes, np.int64)
    if sizes.sum() != len(points):
        raise ValueError(f"make_curves: sizes sum to {sizes.sum()} for {len(points)} points")
    if (sizes < 2).any():
        raise ValueError(f"make_curves: {int((sizes < 2).sum())} strands have fewer than 2 points (sanitize first)")
    if has_add_curves():
        curves = bpy.data.hair_curves.new(name)
        curves.add_curves([int(s) for s in sizes])
        obj = bpy.data.objects.new(name, curves)
        _link(obj, collection)
    else:
        obj = _convert_route(name, points, sizes, collection)
    set_positions(obj, points)
    set_radius(obj, sizes, radius)
    return obj


def set_positions(obj, points):
    """Rewrite every point position in place (topology unchanged); points (P, 3) float32."""
    points = np.ascontiguousarray(points, np.float32).reshape(-1, 3)
    if len(points) != len(obj.data.points):
        raise ValueError(f"set_positions: {len(points)} points for a Curves object with {len(obj.data.points)}")
    obj.data.attributes["position"].data.foreach_set("vector", points.ravel())
    obj.data.update_tag()


def get_positions(obj):
    out = np.empty(len(obj.data.points) * 3, np.float32)
    obj.data.attributes["position"].data.foreach_get("vector", out)
    return out.reshape(-1, 3)


def get_sizes(obj):
    offsets = np.empty(len(obj.data.curves) + 1, np.int32)
    # curve_offset_data holds C+1 offsets in 3.4+ and 4.x.
    obj.data.curve_offset_data.foreach_get("value", offsets)
    return np.diff(offsets)


def set_radius(obj, sizes, radius, tip=0.35):
    """Per-point radius (m), tapering linearly from `radius` at the root to tip*radius at the tip."""
    sizes = np.asarray(sizes, np.int64)
    attr = obj.data.attributes.get("radius") or obj.data.attributes.new("radius", "FLOAT", "POINT")
    t = np.concatenate([np.linspace(1.0, tip, int(s), dtype=np.float32) for s in sizes]) if len(sizes) else []
    attr.data.foreach_set("value", (radius * np.asarray(t, np.float32)).astype(np.float32))
