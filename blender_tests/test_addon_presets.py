"""Presets: save a hair's look under a name, apply it to another hair (its roots kept), the shipped library."""
import json
import os

import bpy
import numpy as np
import pytest

ROOTS = 1000
POINTS = 12


@pytest.fixture()
def config(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))
    return tmp_path / "config"


def _activate(obj):
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj


def test_a_saved_preset_gives_another_hair_the_same_look_and_keeps_its_roots(addon, config):
    from perm_hair import api, curves, hair
    a = api.generate(seed_theta=5, seed_beta=9, roots=ROOTS, points=POINTS, theta_sliders=[1.0], radius=0.0002)
    b = api.generate(seed_theta=2, seed_beta=3, roots=ROOTS, points=16, root_seed=4)
    roots_b = hair.get_latents(b)[2].copy()
    _activate(a)
    assert bpy.ops.perm.preset_save(name="My bob") == {"FINISHED"}
    assert os.path.isfile(os.path.join(str(config), "perm_hair", "presets", "My_bob.json"))
    with pytest.raises(RuntimeError, match="exists"):
        bpy.ops.perm.preset_save(name="My bob")
    _activate(b)
    assert bpy.ops.perm.preset_apply(preset="My bob") == {"FINISHED"}
    ta, ba, _ = hair.get_latents(a)
    tb, bb, rb = hair.get_latents(b)
    np.testing.assert_array_equal(tb, ta)  # a's θ with its slider folded in: the base of b now
    np.testing.assert_array_equal(bb, ba)
    np.testing.assert_array_equal(rb, roots_b)  # b's own roots
    p = hair.get_params(b)
    assert p.points == POINTS and p.radius == pytest.approx(0.0002) and not any(p.theta_sliders)
    assert hair.get_bases(b)[2:] == ("preset", "preset")
    assert len(curves.get_positions(b)) == ROOTS * POINTS
    with pytest.raises(RuntimeError, match="name"):
        bpy.ops.perm.preset_save(name="../escape")


def test_the_shipped_library_applies_and_a_preset_of_another_shape_is_refused(addon, config, tmp_path):
    import perm
    from perm_hair import api, hair
    from perm_hair.core import presets
    names = [n for n, _, shipped in presets.list_presets() if shipped]
    assert {"Short", "Long straight", "Curly"} <= set(names), names
    obj = api.generate(roots=ROOTS, points=POINTS)
    assert bpy.ops.perm.preset_apply(preset="Long straight") == {"FINISHED"}
    with open(presets.find("Long straight")[0]) as f:
        want = json.load(f)["preset"]["describe"]["length_cm"]
    from perm_hair import curves
    assert hair.get_params(obj).points == 32  # the preset's look
    p = curves.get_positions(obj).reshape(ROOTS, 32, 3)
    length = 100 * np.linalg.norm(np.diff(p, axis=1), axis=2).sum(1).mean()
    assert length == pytest.approx(want, rel=0.15)  # the library's longest straight style (other roots)
    # A preset of a tiny model does not fit the compact model's latents: refused, nothing changed.
    tiny = perm.Model.random("tiny", seed=1)
    presets.save("Tiny", tiny, *tiny.sample(seed=1), {"points": 8})
    before = hair.get_latents(obj)
    with pytest.raises(RuntimeError, match="Tiny.json"):
        bpy.ops.perm.preset_apply(preset="Tiny")
    after = hair.get_latents(obj)
    for x, y in zip(before, after):
        np.testing.assert_array_equal(x, y)
