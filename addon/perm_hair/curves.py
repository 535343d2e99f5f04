"""Writing strands into Blender hair Curves objects (the bpy layer of the add-on).

Strands arrive as flat float32 points (P, 3) and int sizes (C,), our frame = Blender's (metres, +Z up).
Two routes, chosen by feature detection:
- Blender 4.0+: ``Curves.add_curves(sizes)`` then ``position_data.foreach_set``;
- Blender 3.4-3.6: a temporary mesh of polylines, a Geometry Nodes "Mesh to Curve" modifier, then
  ``object.convert(target='CURVES')``; the converted curves are then reordered to match the input.
Once the topology exists, updates only rewrite positions (``set_positions``).

Attachment (``attach``): ``surface`` + ``surface_uv_map``, a CURVE-domain FLOAT2 ``surface_uv_coordinate``,
parenting with an identity parent inverse (hair object space = surface object space), the surface's rest
position, and a Geometry Nodes modifier with a "Deform Curves on Surface" node: deforming or moving the
surface moves the roots with it. ``hair_material`` makes a Principled Hair BSDF material for Cycles.
"""
import bpy
import numpy as np


def has_add_curves():
    return "add_curves" in bpy.types.Curves.bl_rna.functions


def _link(obj, collection):
    (collection or bpy.context.scene.collection).objects.link(obj)


def _convert_route(name, points, sizes, collection):
    """3.4-3.6: mesh of polylines -> Geometry Nodes Mesh to Curve -> object.convert. With equal sizes
    (every Perm hair) the mesh holds one edge per strand and a Resample Curve node makes the points: the
    topology is all that matters here, positions are written afterwards (100x fewer mesh vertices)."""
    uniform = len(sizes) > 0 and int(sizes.min()) == int(sizes.max()) and int(sizes[0]) > 2
    mesh = bpy.data.meshes.new(name + "_polylines")
    if uniform:
        n, P = len(sizes), int(sizes[0])
        ends = points.reshape(n, P, 3)[:, [0, P - 1]].copy()
        ends[:, 1] += np.float32(1e-3)  # a non-degenerate edge even for a collapsed strand
        mesh.vertices.add(2 * n)
        mesh.vertices.foreach_set("co", ends.ravel())
        edges = np.arange(2 * n, dtype=np.int32)
        mesh.edges.add(n)
        mesh.edges.foreach_set("vertices", edges)
    else:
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
    _new_group_socket(group, "INPUT", "Geometry")
    _new_group_socket(group, "OUTPUT", "Geometry")
    gin = group.nodes.new("NodeGroupInput")
    gout = group.nodes.new("NodeGroupOutput")
    m2c = group.nodes.new("GeometryNodeMeshToCurve")
    group.links.new(gin.outputs[0], m2c.inputs["Mesh"])
    curve_out = m2c.outputs["Curve"]
    if uniform:
        res = group.nodes.new("GeometryNodeResampleCurve")
        res.mode = "COUNT"
        res.inputs["Count"].default_value = P
        group.links.new(curve_out, res.inputs["Curve"])
        curve_out = res.outputs["Curve"]
    group.links.new(curve_out, gout.inputs[0])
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
    if len(sizes) == 0:
        return
    if int(sizes.min()) == int(sizes.max()):  # equal strands: one taper, tiled
        taper = np.linspace(1.0, tip, int(sizes[0]), dtype=np.float32) * np.float32(radius)
        attr.data.foreach_set("value", np.tile(taper, len(sizes)))
        return
    starts = np.repeat(np.cumsum(sizes) - sizes, sizes)
    along = (np.arange(int(sizes.sum())) - starts) / np.repeat(np.maximum(sizes - 1, 1), sizes)
    t = 1.0 - (1.0 - tip) * along
    attr.data.foreach_set("value", (radius * t).astype(np.float32))


def set_curve_type(obj, curve_type="CATMULL_ROM"):
    """'CATMULL_ROM' (Blender's default for new curves) or 'POLY'. 4.x: Curves.set_types; 3.4 keeps the
    default (its type-count cache does not follow a written attribute)."""
    if curve_type not in ("CATMULL_ROM", "POLY"):
        raise ValueError("set_curve_type: curve_type must be CATMULL_ROM or POLY, got %r" % (curve_type,))
    if "set_types" in obj.data.bl_rna.functions:
        obj.data.set_types(type=curve_type)
        return True
    return curve_type == "CATMULL_ROM"


def _new_group_socket(group, in_out, name, socket_type="NodeSocketGeometry"):
    if hasattr(group, "interface"):  # 4.0+
        group.interface.new_socket(name, in_out=in_out, socket_type=socket_type)
    elif in_out == "INPUT":
        group.inputs.new(socket_type, name)
    else:
        group.outputs.new(socket_type, name)


def deform_on_surface_group(name="Perm Deform Curves on Surface"):
    """A node group: Group Input -> Deform Curves on Surface -> Group Output (shared by hair objects)."""
    group = bpy.data.node_groups.get(name)
    if group is not None:
        return group
    group = bpy.data.node_groups.new(name, "GeometryNodeTree")
    _new_group_socket(group, "INPUT", "Geometry")
    _new_group_socket(group, "OUTPUT", "Geometry")
    if hasattr(group, "is_modifier"):
        group.is_modifier = True
    gin = group.nodes.new("NodeGroupInput")
    gout = group.nodes.new("NodeGroupOutput")
    deform = group.nodes.new("GeometryNodeDeformCurvesOnSurface")
    gin.location, deform.location, gout.location = (-300, 0), (0, 0), (300, 0)
    group.links.new(gin.outputs[0], deform.inputs[0])
    group.links.new(deform.outputs[0], gout.inputs[0])
    return group


def set_surface_uv(obj, uv):
    """Per-curve surface uv (C, 2) float32 in the surface's UV map (where each root sits)."""
    uv = np.ascontiguousarray(uv, np.float32).reshape(-1, 2)
    if len(uv) != len(obj.data.curves):
        raise ValueError("set_surface_uv: %d uvs for %d curves" % (len(uv), len(obj.data.curves)))
    attr = obj.data.attributes.get("surface_uv_coordinate")
    if attr is None or attr.domain != "CURVE" or attr.data_type != "FLOAT2":
        if attr is not None:
            obj.data.attributes.remove(attr)
        attr = obj.data.attributes.new("surface_uv_coordinate", "FLOAT2", "CURVE")
    attr.data.foreach_set("vector", uv.ravel())


def attach(obj, surface, uv_map, uv):
    """Attach hair Curves `obj` to mesh object `surface` (roots given in the surface's object space).

    uv (C, 2): each root's coordinate in the UV map named `uv_map` of the surface (non-overlapping there).
    """
    if surface.type != "MESH":
        raise ValueError("attach: the surface %r is a %s, expected a mesh" % (surface.name, surface.type))
    if uv_map not in surface.data.uv_layers:
        raise ValueError("attach: the surface %r has no UV map %r" % (surface.name, uv_map))
    obj.data.surface = surface
    obj.data.surface_uv_map = uv_map
    set_surface_uv(obj, uv)
    obj.parent = surface
    obj.matrix_parent_inverse.identity()
    obj.matrix_world = surface.matrix_world.copy()
    surface.add_rest_position_attribute = True
    mod = obj.modifiers.get("Surface Deform") or obj.modifiers.new("Surface Deform", "NODES")
    mod.node_group = deform_on_surface_group()
    set_follow(obj, surface_deforms(surface))
    return mod


# Modifiers that move a mesh's vertices (Deform Curves on Surface has work to do only then).
DEFORMERS = {"ARMATURE", "LATTICE", "MESH_DEFORM", "SURFACE_DEFORM", "CAST", "CURVE", "DISPLACE", "HOOK",
             "LAPLACIANDEFORM", "SIMPLE_DEFORM", "SMOOTH", "CORRECTIVE_SMOOTH", "LAPLACIANSMOOTH", "WARP", "WAVE",
             "SHRINKWRAP", "NODES", "MESH_CACHE", "MESH_SEQUENCE_CACHE", "SOFT_BODY", "CLOTH"}


def surface_deforms(surface):
    """Whether the mesh can deform (shape keys, a deforming modifier, an armature parent): then the hair's
    Deform Curves on Surface modifier must run. It costs ~0.3 s per evaluation at 10k strands in Blender 3.4
    whatever the surface does, so it is off on a head that cannot move."""
    if surface is None or surface.type != "MESH":
        return False
    if surface.data.shape_keys is not None:
        return True
    if surface.parent is not None and surface.parent_type in ("ARMATURE", "LATTICE"):
        return True
    return any(m.type in DEFORMERS for m in surface.modifiers)


def deform_modifier(obj):
    mod = obj.modifiers.get("Surface Deform")
    return mod if mod is not None and mod.type == "NODES" else None


def follows(obj):
    mod = deform_modifier(obj)
    return bool(mod is not None and mod.show_viewport)


def set_follow(obj, on):
    """Run (or skip) the hair's Deform Curves on Surface modifier, in the viewport and in renders."""
    mod = deform_modifier(obj)
    if mod is not None and (mod.show_viewport != bool(on) or mod.show_render != bool(on)):
        mod.show_viewport = mod.show_render = bool(on)
    return mod


def hair_material(name="Perm Hair", melanin=0.65, redness=0.35, roughness=0.3):
    """A Principled Hair BSDF material (melanin parametrisation) for Cycles; reused when it exists."""
    mat = bpy.data.materials.get(name)
    if mat is not None:
        return mat
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    bsdf = nt.nodes.new("ShaderNodeBsdfHairPrincipled")
    bsdf.parametrization = "MELANIN"
    for key, value in (("Melanin", melanin), ("Melanin Redness", redness), ("Roughness", roughness)):
        if key in bsdf.inputs:
            bsdf.inputs[key].default_value = value
    bsdf.location, out.location = (-300, 0), (0, 0)
    nt.links.new(bsdf.outputs[0], out.inputs["Surface"])
    return mat


def set_material(obj, mat):
    if not obj.data.materials:
        obj.data.materials.append(mat)
    else:
        obj.data.materials[0] = mat


def get_surface_uv(obj):
    attr = obj.data.attributes.get("surface_uv_coordinate")
    out = np.empty(len(obj.data.curves) * 2, np.float32)
    attr.data.foreach_get("vector", out)
    return out.reshape(-1, 2)


def evaluated_positions(obj, depsgraph=None):
    """Point positions (P, 3) float32 after modifiers (the deformed hair), in the hair's object space."""
    depsgraph = depsgraph or bpy.context.evaluated_depsgraph_get()
    ev = obj.evaluated_get(depsgraph)
    out = np.empty(len(ev.data.points) * 3, np.float32)
    ev.data.attributes["position"].data.foreach_get("vector", out)
    return out.reshape(-1, 3)


def replace_topology(obj, points, sizes):
    """Give `obj` new Curves data with `sizes` curves holding `points`, keeping its surface, UV map name,
    materials and modifiers (the object, its ID properties and its parent stay)."""
    points = np.ascontiguousarray(points, np.float32).reshape(-1, 3)
    sizes = np.asarray(sizes, np.int64)
    old = obj.data
    if has_add_curves():
        data = bpy.data.hair_curves.new(old.name)
        data.add_curves([int(s) for s in sizes])
    else:
        tmp = make_curves(obj.name + "_tmp", points, sizes)
        data = tmp.data
        bpy.data.objects.remove(tmp)
    data.surface = old.surface
    data.surface_uv_map = old.surface_uv_map
    for m in old.materials:
        data.materials.append(m)
    obj.data = data
    set_positions(obj, points)
    if old.users == 0:
        bpy.data.hair_curves.remove(old)
    return obj
