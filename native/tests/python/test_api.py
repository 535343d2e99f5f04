"""The Python API's shape (issue 29 item 9): submodules that mirror the C++ areas, named results."""
import importlib

import numpy as np
import pytest

import perm
from perm import _areas, _perm


def test_every_native_name_is_in_exactly_one_area():
    public = {n for n in dir(_perm) if not n.startswith("_")}
    placed = {}
    for area, names in _areas.AREAS.items():
        for native in names.values():
            placed.setdefault(native, []).append(area)
    twice = {n: a for n, a in placed.items() if len(a) > 1}
    assert not twice, "in several areas: %s" % twice
    missing = sorted(public - set(placed) - _areas.TOP_LEVEL)
    assert not missing, "native names with no area in perm/_areas.py: %s" % missing
    stale = sorted(set(placed) - public)
    assert not stale, "perm/_areas.py names what perm._perm does not have: %s" % stale


@pytest.mark.parametrize("area", sorted(_areas.AREAS))
def test_a_submodule_holds_its_areas_native_objects(area):
    mod = importlib.import_module("perm." + area)
    assert getattr(perm, area) is mod  # imported with perm
    assert sorted(mod.__all__) == sorted(_areas.AREAS[area])
    for public, native in _areas.AREAS[area].items():
        assert getattr(mod, public) is getattr(_perm, native), (area, public)


# The top level of perm, as its docstring states the rule: the model and its assets, the core data types,
# the build queries and the submodules. Anything else public there is a leftover flat alias or a new name
# that belongs in an area.
TOP_LEVEL = {
    "Model", "PermOutput", "assets_dir", "default_head", "default_codec", "default_model_path",
    "Strands", "Head", "UserHead", "StrandCodec", "Camera", "system_info", "set_kernel_isa",
    "hair", "io", "codec", "scalp", "groom", "fit", "train", "model",
}
LAZY_SUBMODULES = {"params", "convert", "batch"}  # pure Python, present once something imported them


def test_the_top_level_holds_only_the_intended_names():
    public = {n for n in dir(perm) if not n.startswith("_")} - LAZY_SUBMODULES
    assert public == TOP_LEVEL, ("unexpected: %s; missing: %s" % (sorted(public - TOP_LEVEL), sorted(TOP_LEVEL - public)))
    assert sorted(perm.__all__) == sorted(TOP_LEVEL)
    for n in TOP_LEVEL:  # every intended name is stated in the package docstring
        assert "perm." + n in perm.__doc__, n


def test_core_types_are_the_areas_objects():
    assert perm.Strands is perm.hair.Strands and perm.Head is perm.scalp.Head and perm.Camera is perm.fit.Camera
    assert perm.UserHead is perm.scalp.UserHead and perm.StrandCodec is perm.codec.StrandCodec


@pytest.mark.parametrize("flat", ["read_hair", "groom_sample_style", "rasterize", "strand_lengths", "MAX_COEFFS",
                                  "train_all", "PermModel", "write_file_atomic"])
def test_flat_aliases_are_gone(flat):
    assert hasattr(_perm, flat)
    with pytest.raises(AttributeError):
        getattr(perm, flat)


def test_sample_roots_returns_named_fields(assets_dir):
    head = perm.scalp.Head.load(str(assets_dir / "head"))
    r = head.sample_roots(50, seed=3)
    assert type(r).__name__ == "RootSample" and r._fields == ("positions", "normals", "spacing")
    pos, normals, spacing = r  # still a tuple
    assert pos is r.positions and r.positions.shape == (50, 3) and spacing == r.spacing == 0
    np.testing.assert_allclose(np.linalg.norm(r.normals, axis=1), 1, atol=1e-5)
    # the roots lie on the head: the closest points of the roots are the roots themselves
    cp = head.closest_point(r.positions)
    assert cp._fields == ("points", "distances", "faces")
    assert float(np.max(cp.distances)) < 1e-5 and cp.faces.dtype == np.int32
    sdf = head.sdf_gradient(r.positions + 0.05 * r.normals)
    assert sdf._fields == ("distances", "gradients")
    assert np.all(sdf.distances > 0.02)  # 5 cm out along the normal is outside


def test_sanitize_returns_named_fields():
    pts = np.zeros((6, 3), np.float32)
    pts[1, 2] = 0.1
    pts[3, 2] = np.nan
    s = perm.Strands(pts, np.array([0, 2, 4, 6]))
    r = perm.hair.sanitize(s)
    assert r._fields == ("strands", "report")
    assert len(r.strands) == 1 and r.report.dropped_non_finite == 1 and r.report.dropped_zero_length == 1


def test_one_public_model_class():
    # perm.Model is the model; the bare binding it wraps is not a second public class
    assert not hasattr(perm, "PermModel")
    classes = [n for n in dir(perm) if not n.startswith("_") and isinstance(getattr(perm, n), type) and "Model" in n]
    assert classes == ["Model"], classes
    assert isinstance(perm.Model.random("tiny", seed=1).native, perm._perm.PermModel)
