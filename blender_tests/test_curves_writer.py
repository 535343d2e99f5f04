"""The Curves writer in real Blender: grown strands land in a hair Curves object exactly, and render."""
import os
import tempfile

import bpy
import numpy as np
import pytest

import perm
from perm_hair import curves


@pytest.fixture(scope="module")
def groom(assets_dir):
    head = perm.Head.load(str(assets_dir / "head"))
    env = perm.groom.GroomEnvironment(head)
    positions, normals = head.sample_roots(400, 2)[:2]
    strands, has_hair = env.grow(perm.groom.sample_style(4, "layered"), positions, normals, points=32)
    return head, strands


def test_perm_module_runs_inside_blender():
    assert perm.__version__
    s = perm.Strands.from_array(np.zeros((2, 5, 3), np.float32))
    assert s.num_points == 10


def test_written_positions_read_back_equal(groom):
    _, strands = groom
    sizes = np.diff(strands.offsets)
    obj = curves.make_curves("perm_hair", strands.points, sizes)
    assert obj.type == "CURVES"
    np.testing.assert_array_equal(curves.get_sizes(obj), sizes)
    np.testing.assert_array_equal(curves.get_positions(obj), strands.points)
    # Updating positions in place keeps the topology and lands exactly.
    moved = strands.points + np.float32(0.01)
    curves.set_positions(obj, moved)
    np.testing.assert_array_equal(curves.get_positions(obj), moved)


def test_ragged_strands_and_bad_input():
    rng = np.random.default_rng(1)
    sizes = rng.integers(2, 12, 200)
    pts = rng.normal(size=(int(sizes.sum()), 3)).astype(np.float32)
    obj = curves.make_curves("ragged", pts, sizes)
    np.testing.assert_array_equal(curves.get_sizes(obj), sizes)
    np.testing.assert_array_equal(curves.get_positions(obj), pts)
    with pytest.raises(ValueError, match="sizes"):
        curves.make_curves("bad", pts, sizes[:-1])
    with pytest.raises(ValueError, match="fewer than 2 points"):
        curves.make_curves("bad", pts[:3], [1, 2])
    with pytest.raises(ValueError, match="set_positions"):
        curves.set_positions(obj, pts[:-1])


def test_writer_leaves_selection_and_active_object_alone():
    bpy.ops.mesh.primitive_cube_add()
    cube = bpy.context.view_layer.objects.active
    cube.select_set(True)
    curves.make_curves("h", np.zeros((4, 3), np.float32) + np.arange(4, dtype=np.float32)[:, None], [4])
    assert bpy.context.view_layer.objects.active == cube
    assert cube.select_get()


def test_cycles_renders_hair_where_the_hair_is(groom):
    # An orthographic camera looking at the hair from the front; the hair is the only thing in the scene,
    # so every lit pixel must lie inside the hair's projected bounding box and there must be many.
    _, strands = groom
    obj = curves.make_curves("hair", strands.points, np.diff(strands.offsets), radius=0.002)
    mat = bpy.data.materials.new("hair")
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    emit = nt.nodes.new("ShaderNodeEmission")
    nt.links.new(emit.outputs[0], out.inputs["Surface"])
    obj.data.materials.append(mat)
    scene = bpy.context.scene
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    cam.data.type = "ORTHO"
    cam.data.ortho_scale = 0.6
    cam.location = (0.0, -1.0, 0.0)
    cam.rotation_euler = (np.pi / 2, 0.0, 0.0)  # looking along +Y, Z up
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 1
    scene.cycles.use_denoising = False
    scene.render.resolution_x = scene.render.resolution_y = 64
    world = bpy.data.worlds.new("w")
    scene.world = world
    world.color = (0, 0, 0)
    path = os.path.join(tempfile.mkdtemp(), "hair.png")
    scene.render.filepath = path
    bpy.ops.render.render(write_still=True)
    img = bpy.data.images.load(path)
    px = np.array(img.pixels[:], np.float32).reshape(64, 64, 4)[::-1]  # top row first
    lit = px[..., :3].max(-1) > 0.2
    assert lit.sum() > 50, "no hair pixels in the render"
    # Projected bounds of the hair: x -> column, z -> row (ortho, 0.6 m across 64 px).
    p = strands.points
    col = (p[:, 0] / 0.6 + 0.5) * 64
    row = (0.5 - p[:, 2] / 0.6) * 64
    rows, cols = np.nonzero(lit)
    assert cols.min() >= col.min() - 2 and cols.max() <= col.max() + 2
    assert rows.min() >= row.min() - 2 and rows.max() <= row.max() + 2
