"""Import Hair and Export in every hair format (issue 31 item 7): a file written by perm (or by hand, as other
tools write them) becomes a Curves object with the same points, attached to the head when its roots are on it."""
import os

import bpy
import numpy as np
import pytest

import perm

ROOTS, POINTS = 1000, 8
FORMATS = (".data", ".hair", ".ply", ".obj", ".bin", ".npy", ".npz", ".usda")


def _pos(obj):
    from perm_hair import curves
    return curves.get_positions(obj)


@pytest.fixture()
def hair_obj(addon):
    from perm_hair import api
    return api.generate(seed_theta=3, seed_beta=4, roots=ROOTS, points=POINTS)


@pytest.mark.parametrize("ext", FORMATS)
def test_export_then_import_gives_the_same_strands_on_the_head(hair_obj, tmp_dir, ext):
    from perm_hair import api, curves
    head = hair_obj.data.surface
    path = str(tmp_dir / ("h" + ext))
    assert api.export(hair_obj, path) == path
    before = set(bpy.data.objects)
    obj, note = api.import_hair(path, surface=head)
    assert set(bpy.data.objects) - before == {obj}
    assert obj.type == "CURVES" and len(obj.data.curves) == ROOTS  # zero-length strands (no hair) are kept
    assert list(curves.get_sizes(obj)) == [POINTS] * ROOTS
    # every format here is lossless for float32 points (text ones print the shortest round-trip text)
    np.testing.assert_array_equal(_pos(obj), _pos(hair_obj))
    assert obj.data.surface == head and obj.parent == head, note
    assert "attached" in note
    np.testing.assert_allclose(curves.get_surface_uv(obj), curves.get_surface_uv(hair_obj), atol=1e-5)


def test_a_file_in_centimetres_and_y_up_lands_on_the_head_with_units_and_frame(hair_obj, tmp_dir):
    from perm_hair import api
    head = hair_obj.data.surface
    s = api.strands_of(hair_obj)
    other = perm.io.convert_frame(s, "blender", "usc")  # Y-up, metres
    other.points[:] *= 100.0  # centimetres
    path = str(tmp_dir / "cm_yup.ply")
    perm.io.write_hair(path, other)
    far, note = api.import_hair(path, surface=head)  # taken as metres, +Z up: far off the head
    assert far.parent is None and "not attached" in note and "units and frame" in note
    obj, note = api.import_hair(path, surface=head, units="cm", frame="usc")
    assert obj.parent == head, note
    np.testing.assert_allclose(_pos(obj), _pos(hair_obj), atol=2e-6)


def test_usda_units_are_the_files_own(hair_obj, tmp_dir):
    """A USD layer in centimetres, Y-up (as Maya and Houdini write), imported on auto: metres, +Z up."""
    from perm_hair import api
    s = api.strands_of(hair_obj)
    p = np.asarray(perm.io.convert_frame(s, "blender", "perm").points)  # the perm frame: Y-up (x, z, -y), cm
    counts = np.diff(np.asarray(s.offsets))
    text = ['#usda 1.0', '(', '    metersPerUnit = 0.01', '    upAxis = "Y"', ')', '',
            'def Xform "groom"', '{', '    def BasisCurves "strands"', '    {',
            '        uniform token type = "linear"',
            '        int[] curveVertexCounts = [%s]' % ", ".join(str(int(c)) for c in counts),
            '        point3f[] points = [%s]' % ", ".join("(%r, %r, %r)" % tuple(map(float, q)) for q in p),
            '    }', '}', '']
    path = tmp_dir / "maya_like.usda"
    path.write_text("\n".join(text))
    obj, note = api.import_hair(str(path), surface=hair_obj.data.surface)
    assert obj.parent == hair_obj.data.surface, note
    np.testing.assert_allclose(_pos(obj), _pos(hair_obj), atol=1e-5)
    with pytest.raises(ValueError, match="says its units"):
        api.import_hair(str(path), units="mm")


def test_the_operator_imports_onto_the_perm_head_and_refusals_are_reports(hair_obj, tmp_dir):
    from perm_hair import api
    path = str(tmp_dir / "op.usda")
    api.export(hair_obj, path)
    bpy.ops.object.select_all(action="DESELECT")
    assert bpy.ops.perm.import_hair(filepath=path) == {"FINISHED"}
    obj = bpy.context.active_object
    assert obj is not hair_obj and obj.type == "CURVES" and obj.parent == hair_obj.data.surface
    count = len(bpy.data.objects)
    bad = tmp_dir / "broken.npy"
    bad.write_bytes(b"\x93NUMPY\x01\x00\x10\x00{'descr': '<f4'" + b" " * 40)
    with pytest.raises(RuntimeError, match="broken.npy"):  # bpy.ops turns the ERROR report into this
        bpy.ops.perm.import_hair(filepath=str(bad))
    with pytest.raises(RuntimeError, match="extension"):
        bpy.ops.perm.import_hair(filepath=str(tmp_dir / "x.txt"))
    with pytest.raises(RuntimeError, match="no such file"):
        bpy.ops.perm.import_hair(filepath=str(tmp_dir / "missing.ply"))
    assert len(bpy.data.objects) == count  # a refused file adds nothing


def test_loose_vertices_need_points_per_strand_and_nan_strands_are_dropped(addon, tmp_dir):
    from perm_hair import api
    a = np.random.default_rng(1).normal(size=(12, 5, 3)).astype(np.float32)
    a[3, 2] = np.nan
    path = str(tmp_dir / "flat.npy")
    np.save(path, a.reshape(-1, 3))  # (M, 3): no strand boundaries in the file
    with pytest.raises((ValueError, RuntimeError), match="points_per_strand|points-per-strand|per strand"):
        api.import_hair(path)
    obj, note = api.import_hair(path, points_per_strand=5)
    assert len(obj.data.curves) == 11 and "1 of 12 strands dropped" in note
    assert obj.parent is None
