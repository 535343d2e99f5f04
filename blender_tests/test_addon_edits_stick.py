"""Edits stick: sliders are offsets from the object's base latents (whatever set them), Reset returns to that
base, only a new seed replaces it (and says so); saved files reopen in sync; limits report instead of clamping."""
import json

import bpy
import numpy as np
import pytest

ROOTS = 1000
POINTS = 12


def _pos(obj):
    from perm_hair import curves
    return curves.get_positions(obj).copy()


def _entry(obj):
    from perm_hair import hair
    from perm_hair.core import model
    return model.get_model(hair.get_params(obj).model_path)


def _theta_offset(entry, sliders):
    """Σ a_i σ_i d_i computed here from the model entry's directions (W: one offset for every layer)."""
    d = np.asarray(entry.theta_dirs, np.float64)
    off = sum(a * float(entry.theta_sigma[i]) * d[i] for i, a in enumerate(sliders))
    return np.asarray(off, np.float64).reshape(-1, entry.model.w_dim)


def _beta_offset(entry, sliders):
    d = np.asarray(entry.beta_dirs, np.float64)
    return sum(a * float(entry.beta_sigma[i]) * d[i] for i, a in enumerate(sliders))[None]


@pytest.fixture()
def pair(addon):
    from perm_hair import api
    a = api.generate(seed_theta=1, seed_beta=2, roots=ROOTS, points=POINTS, name="A")
    b = api.generate(seed_theta=6, seed_beta=9, roots=ROOTS, points=POINTS, name="B")
    return a, b


def test_a_theta_slider_nudges_a_fitted_haircut_instead_of_restoring_the_seeds(pair):
    from perm_hair import api, hair
    a, b = pair
    fitted, _, _ = hair.get_latents(b)            # stands for a fit's result: another haircut
    _, beta_a, _ = hair.get_latents(a)
    hair.set_bases(a, fitted, beta_a)             # what Fit to Curves / Fit to Image apply
    assert a["perm_theta_origin"] == "fit"
    at_fit = _pos(a)
    api.set_params(a, theta_sliders=[0.05])
    entry = _entry(a)
    np.testing.assert_allclose(hair.get_latents(a)[0], fitted + _theta_offset(entry, [0.05]), atol=1e-5)
    # A strand whose root's texel turns from bald to hair (or back) at the haircut's edge jumps by its length;
    # that is the edge moving, not the seed's haircut coming back: compare the strands with hair both times.
    before, after = at_fit.reshape(ROOTS, POINTS, 3), _pos(a).reshape(ROOTS, POINTS, 3)
    hair_before = np.linalg.norm(np.diff(before, axis=1), axis=2).sum(1) > 1e-3
    hair_after = np.linalg.norm(np.diff(after, axis=1), axis=2).sum(1) > 1e-3
    assert (hair_before != hair_after).sum() <= ROOTS // 100, "a 0.05 σ nudge moved the haircut's edge by many roots"
    both = hair_before & hair_after
    moved = np.abs(after[both] - before[both]).max()
    seeds = hair.get_latents(api.generate(seed_theta=1, seed_beta=2, roots=ROOTS, points=POINTS, name="C"))[0]
    assert not np.allclose(hair.get_latents(a)[0], seeds + _theta_offset(entry, [0.05]), atol=1e-3)
    assert moved < 0.05, "a 0.05 σ nudge moved the hair %.3f m: the seed's haircut came back" % moved
    # Reset: back to the fitted haircut exactly; Update with nothing changed: nothing moves.
    bpy.context.view_layer.objects.active = a
    assert bpy.ops.perm.reset() == {"FINISHED"}
    np.testing.assert_array_equal(hair.get_latents(a)[0], fitted)
    np.testing.assert_array_equal(_pos(a), at_fit)
    assert bpy.ops.perm.update() == {"FINISHED"}
    np.testing.assert_array_equal(_pos(a), at_fit)
    # ψ truncates a seed's haircut only: the fitted one stays.
    api.set_params(a, truncation=0.4)
    np.testing.assert_array_equal(hair.get_latents(a)[0], fitted)
    # A new seed replaces it, and says so.
    res = api.set_params(a, seed_theta=3)
    assert "replaced the fitted haircut" in res.note and a["perm_note"] == res.note
    np.testing.assert_array_equal(hair.get_latents(a)[0], entry.model.sample_theta(3, truncation=0.4))
    assert a["perm_theta_origin"] == "seed"
    api.set_params(a, truncation=0.9)  # now ψ redraws the seed's haircut
    np.testing.assert_array_equal(hair.get_latents(a)[0], entry.model.sample_theta(3, truncation=0.9))


def test_curl_sliders_reset_and_update_keep_transferred_curls(pair):
    from perm_hair import api, hair
    a, b = pair
    api.set_params(a, beta_sliders=[1.0])         # a slider set before the transfer
    api.transfer_curls(a, b)
    donor = hair.get_latents(b)[1]
    np.testing.assert_array_equal(hair.get_latents(a)[1], donor)
    assert a.perm_hair_settings.beta_sliders[0] == 0.0, "the transferred curls become the base: sliders at 0"
    transferred = _pos(a)
    api.set_params(a, beta_sliders=[0.5])
    np.testing.assert_allclose(hair.get_latents(a)[1], donor + _beta_offset(_entry(a), [0.5]), atol=1e-5)
    bpy.context.view_layer.objects.active = a
    assert bpy.ops.perm.reset() == {"FINISHED"}
    np.testing.assert_array_equal(hair.get_latents(a)[1], donor)
    np.testing.assert_array_equal(_pos(a), transferred)
    assert bpy.ops.perm.update() == {"FINISHED"}
    np.testing.assert_array_equal(_pos(a), transferred)
    api.set_params(a, seed_theta=4)               # a new haircut keeps transferred curls
    np.testing.assert_array_equal(hair.get_latents(a)[1], donor)
    res = api.set_params(a, seed_beta=11)
    assert "replaced the transferred curls" in res.note


def test_reopening_a_file_and_updating_moves_nothing(pair, tmp_path):
    from perm_hair import api, hair
    a, b = pair
    api.transfer_curls(a, b)
    api.set_params(a, theta_sliders=[0.7, -0.3], beta_sliders=[0.4])
    pts, name = _pos(a), a.name
    path = str(tmp_path / "edited.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=path)
    obj = bpy.data.objects[name]
    bpy.context.view_layer.objects.active = obj
    assert bpy.ops.perm.update() == {"FINISHED"}
    np.testing.assert_array_equal(_pos(obj), pts)
    assert obj["perm_beta_origin"] == "transfer"


def test_a_file_saved_without_the_panel_in_sync_opens_with_the_stored_seeds(addon, tmp_path):
    """batch.py writes .blend files without the add-on registered: the panel must show the stored parameters,
    and a slider change must not write the panel's defaults over the stored seeds."""
    from perm_hair import api, hair, props
    obj = api.generate(seed_theta=3, seed_beta=3, roots=ROOTS, points=POINTS)
    theta, beta, _ = hair.get_latents(obj)
    props._muted[0] += 1
    try:  # the state of an object whose panel properties were never written
        obj.perm_hair_settings.seed_theta = 0
        obj.perm_hair_settings.seed_beta = 0
    finally:
        props._muted[0] -= 1
    path = str(tmp_path / "style_00003.blend")
    name = obj.name
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    obj = bpy.data.objects[name]
    s = obj.perm_hair_settings
    assert (s.seed_theta, s.seed_beta) == (3, 3), "the panel opened out of sync with the stored seeds"
    s.beta_sliders[0] = 0.25
    p = hair.get_params(obj)
    assert (p.seed_theta, p.seed_beta) == (3, 3)
    np.testing.assert_array_equal(hair.get_latents(obj)[0], theta)
    np.testing.assert_allclose(hair.get_latents(obj)[1], beta + _beta_offset(_entry(obj), [0.25]), atol=1e-5)


def test_a_property_at_its_float_limit_is_accepted(addon):
    from perm_hair import api, hair
    obj = api.generate(roots=ROOTS, points=POINTS)
    s = obj.perm_hair_settings
    s.radius = 0.0                # clamped by the property to its minimum, held as float32 (9.99999997e-07)
    s.preview_fraction = 0.0
    assert obj.get("perm_error", "") == "", obj["perm_error"]
    assert hair.get_params(obj).radius == pytest.approx(1e-6, rel=1e-6)
    s.radius = 0.0002
    assert obj.get("perm_error", "") == ""


def test_values_beyond_the_limits_are_reported_not_clamped(addon):
    from perm_hair import api, hair
    obj = api.generate(roots=ROOTS, points=POINTS)
    pts = _pos(obj)
    obj.perm_hair_settings.roots = 5000000
    assert "parameter roots: expected 1000..100000, got 5000000" in obj["perm_error"]
    assert hair.get_params(obj).roots == ROOTS and len(obj.data.curves) == ROOTS
    np.testing.assert_array_equal(_pos(obj), pts)
    obj.perm_hair_settings.roots = 2000
    assert obj["perm_error"] == "" and len(obj.data.curves) == 2000


def test_obj_export_writes_polylines_perm_reads_back(addon, tmp_path):
    import perm
    from perm_hair import api
    obj = api.generate(roots=ROOTS, points=POINTS)
    path = str(tmp_path / "hair.obj")
    api.export(obj, path)
    back = perm.io.read_hair(path)
    assert back.num_strands == ROOTS
    np.testing.assert_allclose(np.asarray(back.points).reshape(-1, 3), _pos(obj), atol=1e-5)


def test_render_with_the_users_camera_still_lights_an_unlit_scene(addon, tmp_path):
    from perm_hair import api
    api.generate(roots=ROOTS, points=POINTS)
    cam = bpy.data.objects.new("My camera", bpy.data.cameras.new("My camera"))
    cam.location = (0.0, -1.2, 0.1)
    cam.rotation_euler = (1.5708, 0.0, 0.0)
    bpy.context.scene.collection.objects.link(cam)
    path = str(tmp_path / "r.png")
    api.render(path, samples=2, size=48, camera=cam)
    assert any(o.type == "LIGHT" for o in bpy.context.scene.objects)
    img = bpy.data.images.load(path)
    px = np.asarray(img.pixels[:], np.float32).reshape(48, 48, 4)
    assert px[..., :3].max() > 0.2, "the render is near black: no light"
    # A scene with its own light keeps just that one.
    bpy.ops.wm.read_factory_settings(use_empty=True)
    api.generate(roots=ROOTS, points=POINTS)
    light = bpy.data.objects.new("Key", bpy.data.lights.new("Key", "SUN"))
    bpy.context.scene.collection.objects.link(light)
    api.render(str(tmp_path / "r2.png"), samples=1, size=16)
    assert [o.name for o in bpy.context.scene.objects if o.type == "LIGHT"] == ["Key"]


def test_fit_errors_are_said_once(addon):
    from perm_hair.core import engine, fitting
    with pytest.raises(ValueError) as e:
        fitting.curves_target(np.zeros((0, 3), np.float32), np.zeros(0, np.int32), engine.get_head())
    assert not str(e.value).startswith("Fit to Curves"), "the operator adds its name; the core must not"
