"""The add-on in headless Blender: Add Perm Hair, attachment, stored latents, sliders, edits, export."""
import json
import os
import subprocess
import sys

import bpy
import numpy as np
import pytest

import perm

ROOTS = 1000
POINTS = 12


@pytest.fixture()
def hair_obj(addon):
    from perm_hair import api
    return api.generate(seed_theta=3, seed_beta=4, roots=ROOTS, points=POINTS)


def _pos(obj):
    from perm_hair import curves
    return curves.get_positions(obj)


def test_add_perm_hair_operator_builds_attached_hair(addon):
    assert bpy.ops.perm.add_hair(roots=ROOTS, points=POINTS) == {"FINISHED"}
    obj = bpy.context.view_layer.objects.active
    head = obj.parent
    assert obj.type == "CURVES" and obj["perm_hair"] == 1
    assert head.type == "MESH" and head["perm_head"] == 1
    assert obj.data.surface == head and obj.data.surface_uv_map == "perm_scalp"
    assert head.add_rest_position_attribute
    assert obj.modifiers["Surface Deform"].node_group.nodes.get("Deform Curves on Surface") is not None
    assert len(obj.data.curves) == ROOTS and len(obj.data.points) == ROOTS * POINTS
    assert obj.data.attributes["surface_uv_coordinate"].domain == "CURVE"
    uv = np.empty(ROOTS * 2, np.float32)
    obj.data.attributes["surface_uv_coordinate"].data.foreach_get("vector", uv)
    assert ((uv >= 0) & (uv <= 1)).all(), "scalp roots must sit in the scalp's part of the perm_scalp UV map"
    r = np.empty(ROOTS * POINTS, np.float32)
    obj.data.attributes["radius"].data.foreach_get("value", r)
    assert r.min() > 0 and r[0] > r[POINTS - 1]  # tapered
    mat = obj.data.materials[0]
    assert any(n.bl_idname == "ShaderNodeBsdfHairPrincipled" for n in mat.node_tree.nodes)
    # A second Add on the selected head reuses it instead of importing another one.
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    bpy.context.view_layer.objects.active = head
    assert bpy.ops.perm.add_hair(roots=ROOTS, points=POINTS) == {"FINISHED"}
    assert len([o for o in bpy.data.objects if o.type == "MESH"]) == 1


def test_roots_sit_on_the_scalp_and_follow_it(hair_obj):
    from perm_hair import curves
    head = hair_obj.parent
    roots = _pos(hair_obj)[::POINTS]
    # Moving the head object moves the hair (parent): world positions shift by the same amount.
    head.location = (0.1, -0.2, 0.05)
    bpy.context.view_layer.update()
    mw = np.array(hair_obj.matrix_world)
    world = roots @ mw[:3, :3].T + mw[:3, 3]
    np.testing.assert_allclose(world - roots, np.tile([0.1, -0.2, 0.05], (len(roots), 1)), atol=1e-6)
    # Deforming the scalp (a shape key: rest position stays) moves the roots with it (Deform Curves on Surface).
    # A head that cannot deform skips that modifier (0.3 s per evaluation); one with shape keys turns it on.
    assert not curves.follows(hair_obj) and not curves.surface_deforms(head)
    head.shape_key_add(name="Basis")
    key = head.shape_key_add(name="swell")
    co = np.empty(len(head.data.vertices) * 3, np.float32)
    key.data.foreach_get("co", co)
    co = co.reshape(-1, 3)
    co[:, 2] += 0.03 + 0.2 * co[:, 0]  # a shift plus a shear: not a rigid move
    key.data.foreach_set("co", co.ravel())
    key.value = 1.0
    bpy.context.view_layer.update()
    ev = curves.evaluated_positions(hair_obj)[::POINTS]
    expected = roots[:, 2] + 0.03 + 0.2 * roots[:, 0]
    np.testing.assert_allclose(ev[:, 2], expected, atol=2e-4)
    assert curves.follows(hair_obj)


def test_save_reopen_restores_identical_latents_and_points(hair_obj, tmp_dir):
    from perm_hair import api, hair
    api.set_params(hair_obj, theta_sliders=[0.8, -0.5], beta_sliders=[1.2])
    theta, beta, roots = hair.get_latents(hair_obj)
    params = hair.get_params(hair_obj)
    pts = _pos(hair_obj).copy()
    name = hair_obj.name
    path = str(tmp_dir / "hair.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=path)
    obj = bpy.data.objects[name]
    t2, b2, r2 = hair.get_latents(obj)
    np.testing.assert_array_equal(t2, theta)
    np.testing.assert_array_equal(b2, beta)
    np.testing.assert_array_equal(r2, roots)
    assert hair.get_params(obj) == params
    assert obj.perm_hair_settings.theta_sliders[0] == pytest.approx(0.8)
    np.testing.assert_array_equal(_pos(obj), pts)
    # Regenerating from what the file holds gives the same points bit for bit.
    hair.regenerate(obj)
    np.testing.assert_array_equal(_pos(obj), pts)


def _arc_resample(p, n):
    """Arc-length resampling of one polyline (P, 3) to n points (an independent numpy reference)."""
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    t = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(t, cum, p[:, d]) for d in range(3)], 1)


def test_slider_changes_geometry_as_the_core_predicts(hair_obj):
    from perm_hair import api, hair
    from perm_hair.core import model
    before = _pos(hair_obj).copy()
    api.set_params(hair_obj, theta_sliders=[1.5, 0.0, -1.0])
    after = _pos(hair_obj)
    assert np.abs(after - before).max() > 1e-4, "a θ slider must move the hair"
    # Independent prediction: θ = T(seed, ψ) + Σ a_i σ_i d_i, then the model and the resampling.
    p = hair.get_params(hair_obj)
    entry = model.get_model(p.model_path)
    theta = entry.model.sample_theta(p.seed_theta, truncation=p.truncation) + \
        (1.5 * entry.theta_sigma[0] * entry.theta_dirs[0] - 1.0 * entry.theta_sigma[2] * entry.theta_dirs[2])
    beta = entry.model.sample_beta(p.seed_beta, entry.model.sample_theta(p.seed_theta, truncation=1.0))
    np.testing.assert_array_equal(hair.get_latents(hair_obj)[1], beta)
    np.testing.assert_allclose(hair.get_latents(hair_obj)[0], theta, atol=1e-5)
    roots = hair.get_latents(hair_obj)[2]
    out = entry.model.generate(theta.astype(np.float32), beta, roots, filter=True)
    pred = np.repeat(roots, POINTS, 0).reshape(-1, POINTS, 3)
    strands = np.asarray(out.strands.points, np.float64).reshape(-1, 100, 3)
    pred[np.asarray(out.kept)] = [_arc_resample(st, POINTS) for st in strands]  # numpy, not the add-on's code
    np.testing.assert_allclose(after.reshape(-1, POINTS, 3), pred, atol=2e-5)
    # A β slider leaves θ alone.
    api.set_params(hair_obj, beta_sliders=[2.0])
    np.testing.assert_allclose(hair.get_latents(hair_obj)[0], theta, atol=1e-5)


@pytest.fixture()
def interactive_updates(addon):
    """Property changes go through the debouncing timer, as in a Blender window (not at once, as in -b)."""
    from perm_hair import live
    old = live.set_immediate(False)
    yield live
    live.flush()
    live.set_immediate(old)


def test_live_updates_debounce_and_keep_topology(hair_obj, interactive_updates):
    live = interactive_updates
    curves_data = hair_obj.data
    before = _pos(hair_obj).copy()
    hair_obj.perm_hair_settings.beta_sliders[0] = 1.0  # a property callback: schedules only
    assert hair_obj.name in live.pending()
    np.testing.assert_array_equal(_pos(hair_obj), before)  # no model code ran in the callback
    live.flush()
    assert hair_obj.data == curves_data, "a β change must rewrite positions in place"
    assert np.abs(_pos(hair_obj) - before).max() > 1e-5
    hair_obj.perm_hair_settings.points = POINTS + 4  # topology change -> new curves data
    live.flush()
    assert len(hair_obj.data.points) == ROOTS * (POINTS + 4)
    assert hair_obj.data.surface is not None and "surface_uv_coordinate" in hair_obj.data.attributes


def test_a_pending_update_survives_renaming_the_object(hair_obj, interactive_updates):
    live = interactive_updates
    before = _pos(hair_obj).copy()
    hair_obj.perm_hair_settings.beta_sliders[0] = 1.5
    hair_obj.name = "Renamed hair"
    assert "Renamed hair" in live.pending()
    live.flush()
    assert np.abs(_pos(hair_obj) - before).max() > 1e-5, "the update waiting for the old name was lost"


def test_in_background_mode_a_property_change_takes_effect_at_once(hair_obj):
    from perm_hair import hair, live
    assert bpy.app.background
    before = _pos(hair_obj).copy()
    hair_obj.perm_hair_settings.beta_sliders[1] = 1.0
    assert not live.pending(), "a headless script must not need a flush"
    assert hair.get_params(hair_obj).beta_sliders[1] == pytest.approx(1.0)
    assert np.abs(_pos(hair_obj) - before).max() > 1e-5


def test_preview_updates_only_the_preview_strands(hair_obj):
    from perm_hair import hair
    from perm_hair.core.engine import preview_subset
    before = _pos(hair_obj).reshape(ROOTS, POINTS, 3).copy()
    p = hair.get_params(hair_obj)
    p.beta_sliders = [2.5]
    hair_obj["perm_params"] = json.dumps(p.to_dict())
    sub = preview_subset(ROOTS, 0.25)
    hair.regenerate(hair_obj, {"beta_sliders"}, subset=sub)
    after = _pos(hair_obj).reshape(ROOTS, POINTS, 3)
    rest = np.setdiff1d(np.arange(ROOTS), sub)
    np.testing.assert_array_equal(after[rest], before[rest])
    assert np.abs(after[sub] - before[sub]).max() > 1e-5


def test_transfer_curls_keeps_the_guide_strands(addon):
    from perm_hair import api, hair
    from perm_hair.core import model
    a = api.generate(seed_theta=1, seed_beta=2, roots=ROOTS, points=POINTS, name="A")
    b = api.generate(seed_theta=5, seed_beta=9, roots=ROOTS, points=POINTS, name="B")
    ta, ba, roots = hair.get_latents(a)
    before = _pos(a).copy()
    api.transfer_curls(a, b)
    t2, b2, _ = hair.get_latents(a)
    np.testing.assert_array_equal(t2, ta)
    np.testing.assert_array_equal(b2, hair.get_latents(b)[1])
    assert np.abs(_pos(a) - before).max() > 1e-5
    m = model.get_model("").model
    g0 = m.generate(ta, ba, roots).guide_strands.points
    g1 = m.generate(t2, b2, roots).guide_strands.points
    np.testing.assert_array_equal(np.asarray(g0), np.asarray(g1))


def test_a_new_haircut_redraws_the_seeds_own_curls_but_keeps_transferred_ones(addon):
    """Under the β rule, Seed θ picks the haircut β is drawn for: a new Seed θ redraws β from Seed β for it
    (stored, and shown by the panel's properties); curls that came from elsewhere (transfer) are kept."""
    from perm_hair import api, hair
    from perm_hair.core import model
    m = model.get_model("").model
    # A Seed β and a haircut (Seed θ) on which the rule redraws that β's first draw.
    seed_b, seed_t = next(((b, t) for b in range(2, 10) for t in range(20, 60) if not np.array_equal(
        m.sample_beta(b, m.sample_theta(t, truncation=1.0)), m.sample_beta(b))), (None, None))
    assert seed_b is not None, "the β rule redraws no β seed 2..9 on any θ seed 20..59"
    a = api.generate(seed_theta=1, seed_beta=seed_b, roots=ROOTS, points=POINTS, name="A")
    assert a.perm_hair_settings.beta_rule and a["perm_beta_origin"] == "seed"
    api.set_params(a, seed_theta=seed_t)
    np.testing.assert_array_equal(hair.get_latents(a)[1],
                                  m.sample_beta(seed_b, m.sample_theta(seed_t, truncation=1.0)))
    api.set_params(a, beta_rule=False)
    np.testing.assert_array_equal(hair.get_latents(a)[1], m.sample_beta(seed_b))
    assert a.perm_hair_settings.beta_rule is False and hair.get_params(a).beta_rule is False
    api.set_params(a, beta_rule=True)
    b = api.generate(seed_theta=5, seed_beta=9, roots=ROOTS, points=POINTS, name="B")
    api.transfer_curls(a, b)
    assert a["perm_beta_origin"] == "transfer"
    api.set_params(a, seed_theta=1)
    np.testing.assert_array_equal(hair.get_latents(a)[1], hair.get_latents(b)[1])
    api.set_params(a, seed_beta=7)  # a new Seed β: the seeds' own curls again
    assert a["perm_beta_origin"] == "seed"
    np.testing.assert_array_equal(hair.get_latents(a)[1], m.sample_beta(7, m.sample_theta(1, truncation=1.0)))


def test_interpolate_ends_and_modes(addon):
    from perm_hair import api, hair
    a = api.generate(seed_theta=1, seed_beta=2, roots=ROOTS, points=POINTS, name="A")
    b = api.generate(seed_theta=5, seed_beta=9, roots=ROOTS, points=POINTS, name="B")
    (ta, ba, _), (tb, bb, _) = hair.get_latents(a), hair.get_latents(b)
    m0 = api.interpolate(a, b, 0.0)
    np.testing.assert_allclose(_pos(m0), _pos(a), atol=1e-6)
    m1 = api.interpolate(a, b, 1.0, mode="theta")
    t1, b1, _ = hair.get_latents(m1)
    np.testing.assert_allclose(t1, tb, atol=1e-6)
    np.testing.assert_array_equal(b1, ba)
    mh = api.interpolate(a, b, 0.5, mode="beta")
    np.testing.assert_allclose(hair.get_latents(mh)[1], 0.5 * (ba + bb), atol=1e-6)
    k = api.interpolate_keyframed(a, b, 10)
    sc = bpy.context.scene
    sc.frame_set(sc.frame_start + 10)
    np.testing.assert_allclose(hair.get_latents(k)[0], tb, atol=1e-5)
    with pytest.raises(ValueError, match="mode"):
        api.interpolate(a, b, 0.5, mode="curls")


def test_smooth_removes_high_frequencies(hair_obj):
    from perm_hair import api
    api.set_params(hair_obj, beta_sliders=[3.0], points=40)
    r0 = np.abs(np.diff(_pos(hair_obj).reshape(ROOTS, 40, 3), 2, axis=1)).mean()
    api.set_params(hair_obj, smooth_k=6)
    r1 = np.abs(np.diff(_pos(hair_obj).reshape(ROOTS, 40, 3), 2, axis=1)).mean()
    roots = _pos(hair_obj).reshape(ROOTS, 40, 3)[:, 0]
    api.set_params(hair_obj, smooth_k=2)
    r2 = np.abs(np.diff(_pos(hair_obj).reshape(ROOTS, 40, 3), 2, axis=1)).mean()
    print("roughness k=64 %.4g, k=6 %.4g, k=2 %.4g" % (r0, r1, r2))
    # Fewer coefficients, smoother hair. How much k = 6 removes depends on the model: the shipped one's VAE
    # adds almost no high-frequency residual, so most of the detail is in the first 10 (F's) coefficients.
    assert r2 < r1 < r0
    assert r2 < 0.8 * r0
    from perm_hair import hair
    np.testing.assert_allclose(roots, hair.get_latents(hair_obj)[2], atol=1e-6)


def test_bake_is_plain_curves(hair_obj):
    from perm_hair import hair
    baked = hair.bake(hair_obj)
    assert not hair.is_perm_hair(baked)
    assert not [k for k in baked.keys() if k.startswith("perm_")]
    np.testing.assert_array_equal(_pos(baked), _pos(hair_obj))
    assert baked.data != hair_obj.data


def test_export_native_formats_round_trip(hair_obj, tmp_dir):
    from perm_hair import api
    for ext in ("ply", "data", "hair"):
        path = str(tmp_dir / ("h." + ext))
        assert api.export(hair_obj, path) == path
        s = perm.io.read_hair(path)
        assert s.num_strands == ROOTS
        np.testing.assert_array_equal(np.asarray(s.points), _pos(hair_obj))
    if bpy.app.version < (4, 2, 0) or not hasattr(bpy.ops.wm, "alembic_export"):
        with pytest.raises(RuntimeError, match="Alembic"):
            api.export(hair_obj, str(tmp_dir / "h.abc"))
    with pytest.raises(ValueError, match="extension"):
        api.export(hair_obj, str(tmp_dir / "h.xyz"))


def test_export_operator_reports(hair_obj, tmp_dir):
    bpy.context.view_layer.objects.active = hair_obj
    assert bpy.ops.perm.export(filepath=str(tmp_dir / "op.ply")) == {"FINISHED"}
    assert os.path.isfile(tmp_dir / "op.ply")
    with pytest.raises(RuntimeError, match="extension"):
        bpy.ops.perm.export(filepath=str(tmp_dir / "op.txt"))


def test_bad_model_file_and_bad_parameters_are_reports(addon, tmp_dir):
    from perm_hair import api, live
    bad = tmp_dir / "broken.safetensors"
    bad.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json}......")
    with pytest.raises(RuntimeError, match="broken.safetensors"):  # bpy.ops turns the ERROR report into this
        bpy.ops.perm.add_hair(model_path=str(bad), roots=ROOTS)
    with pytest.raises(RuntimeError, match="not found"):
        bpy.ops.perm.add_hair(model_path=str(tmp_dir / "missing.safetensors"), roots=ROOTS)
    with pytest.raises(ValueError, match="parameter roots"):
        api.generate(roots=5)
    with pytest.raises(ValueError, match="parameter truncation"):
        api.generate(truncation=float("nan"))
    obj = api.generate(roots=ROOTS, points=POINTS)
    pts = _pos(obj).copy()
    obj.perm_hair_settings.model_path = str(bad)  # from the panel: the error lands on the object
    live.flush()
    assert "broken.safetensors" in obj["perm_error"]
    np.testing.assert_array_equal(_pos(obj), pts)  # the user's hair is untouched
    bpy.context.view_layer.objects.active = obj
    with pytest.raises(RuntimeError, match="broken.safetensors"):
        bpy.ops.perm.update()


def test_missing_native_module_gives_one_clear_message(tmp_dir):
    # The bpy-free core in a plain Python whose only perm is an ABI-incompatible build, then none at all.
    addon_dir = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "addon")
    fake = tmp_dir / "py" / "perm"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("from ._perm import *\n")
    (fake / "_perm.cpython-39-x86_64-linux-gnu.so").write_bytes(b"not a library")
    code = ("import sys; sys.path.insert(0, %r); from perm_hair.core import native; "
            "m = native.load(); print('MODULE', m); print('MSG', native.status())" % addon_dir)
    exe = "/usr/bin/python3" if os.path.exists("/usr/bin/python3") else sys.executable
    env = dict(os.environ, PERM_PYTHONPATH=str(tmp_dir / "py"), PYTHONPATH="")
    out = subprocess.run([exe, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "MODULE None" in out.stdout
    assert "cpython-39" in out.stdout and "rebuild" in out.stdout and "Traceback" not in out.stdout + out.stderr
    # A build for this very Python that still fails to load (here: not a library) must say why, not blame the ABI.
    tag = "cpython-%d%d" % sys.version_info[:2] if exe == sys.executable else None
    if tag is None:
        tag = subprocess.run([exe, "-c", "import sys; print('cpython-%d%d' % sys.version_info[:2])"],
                             capture_output=True, text=True, timeout=60).stdout.strip()
    (fake / "_perm.cpython-39-x86_64-linux-gnu.so").unlink()
    (fake / ("_perm.%s-x86_64-linux-gnu.so" % tag)).write_bytes(b"not a library")
    out = subprocess.run([exe, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert "MODULE None" in out.stdout and "could not be loaded" in out.stdout, out.stdout + out.stderr
    assert "rebuild it with this Python" not in out.stdout, out.stdout
    env["PERM_PYTHONPATH"] = str(tmp_dir / "nothing")
    out = subprocess.run([exe, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert "MODULE None" in out.stdout and "not found" in out.stdout, out.stdout + out.stderr


def test_operators_report_a_missing_module(addon):
    from perm_hair.core import native
    saved = dict(native._state)
    try:
        native.reset_for_tests(None, "The Perm native module (perm) was not found. Looked in: nowhere.")
        with pytest.raises(RuntimeError, match="was not found"):
            bpy.ops.perm.add_hair()
    finally:
        native._state.update(saved)
