"""Fit operators, condition renders and parameter files in headless Blender (synchronous path; a tiny
random model saved to a file, so every fit takes a second or two)."""
import json
import os
import struct

import bpy
import numpy as np
import pytest

import perm

ROOTS = 1000
POINTS = 12
SIZE = (96, 96)


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("fitmodel") / "tiny.safetensors")
    perm.Model.random("tiny", seed=3).save(path)
    return path


def _hair(tiny_model, **kw):
    from perm_hair import api
    args = dict(seed_theta=3, seed_beta=4, roots=ROOTS, points=POINTS, model_path=tiny_model)
    args.update(kw)
    return api.generate(**args)


def _activate(obj):
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj


def _camera(rotation=(np.pi / 2, 0.0, 0.0), location=(0.0, -0.75, 0.05), size=SIZE):
    """A 50 mm camera in front of the head (rotation X 90 deg: looking along +Y at the face)."""
    cam = bpy.data.objects.new("Fit Camera", bpy.data.cameras.new("Fit Camera"))
    cam.location = location
    cam.rotation_euler = rotation
    bpy.context.scene.collection.objects.link(cam)
    sc = bpy.context.scene
    sc.camera = cam
    sc.render.resolution_x, sc.render.resolution_y = size
    sc.render.resolution_percentage = 100
    return cam


def _png_size(path):
    with open(path, "rb") as f:
        head = f.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n", path
    return struct.unpack(">II", head[16:24])


def _state():
    """What a cancelled or failed operator must leave alone: objects and every Perm object's latents."""
    out = {"objects": sorted(o.name for o in bpy.data.objects), "images": len(bpy.data.images)}
    for o in bpy.data.objects:
        if o.get("perm_hair"):
            out[o.name] = [list(o[k]) for k in ("perm_theta", "perm_beta", "perm_roots")]
    return out


def _latents(obj):
    from perm_hair import hair
    return hair.get_latents(obj)


def _target_mask(tiny_model, tmp_dir):
    """Render Conditions of another hairstyle: its mask is the image fit's target."""
    other = _hair(tiny_model, seed_theta=11, seed_beta=12, truncation=1.0, theta_sliders=[2.5, -2.5, 2.0])
    _activate(other)
    out = os.path.join(tmp_dir, "target")
    assert bpy.ops.perm.render_conditions(directory=out) == {"FINISHED"}
    bpy.data.objects.remove(other)
    return os.path.join(out, "mask.png")


def test_render_conditions_writes_four_pngs_of_the_camera_size(addon, tiny_model, tmp_dir):
    obj = _hair(tiny_model)
    _camera(size=(120, 90))
    _activate(obj)
    out = os.path.join(tmp_dir, "cond")
    assert bpy.ops.perm.render_conditions(directory=out) == {"FINISHED"}
    for name in ("mask", "depth", "lines", "orientation"):
        assert _png_size(os.path.join(out, name + ".png")) == (120, 90), name
    from perm_hair import fit_ops
    mask = fit_ops.load_image(os.path.join(out, "mask.png"), "mask")
    assert mask.shape == (90, 120, 4) and (mask[..., 0] > 127).sum() > 20, "hair must be visible"


def test_fit_to_curves_makes_a_new_hair_object_with_a_smaller_error(addon, tiny_model):
    from perm_hair import hair
    src = _hair(tiny_model, seed_theta=5, truncation=1.0, theta_sliders=[2.0, -2.0])
    baked = hair.bake(src)
    _activate(baked)
    before = set(bpy.data.objects)
    assert bpy.ops.perm.fit_curves(synchronous=True, model_path=tiny_model, warmup_steps=5, steps=15,
                                   roots_per_step=500, points=POINTS) == {"FINISHED"}
    new = [o for o in bpy.data.objects if o not in before]
    assert len(new) == 1 and hair.is_perm_hair(new[0]), "exactly one new Perm hair object"
    fit = json.loads(new[0]["perm_fit"])
    assert fit["position_error"] < fit["initial_position_error"], fit
    assert fit["used"] > 0 and fit["off_scalp"] == 0
    th, be, roots = _latents(new[0])
    assert th.shape[0] > 0 and np.isfinite(th).all() and np.isfinite(be).all()
    assert bpy.context.view_layer.objects.active == new[0]
    assert new[0].data.surface == src.data.surface  # on the same head, no second head imported


def test_fit_to_curves_rejects_a_groom_away_from_the_head_and_cancel_leaves_no_object(addon, tiny_model):
    from perm_hair import hair
    baked = hair.bake(_hair(tiny_model))
    _activate(baked)
    state = _state()
    assert bpy.ops.perm.fit_curves(synchronous=True, model_path=tiny_model, steps=50, cancel_after=2) == {"CANCELLED"}
    assert _state() == state
    baked.location = (0.0, 0.0, 0.5)  # the groom floats 0.5 m above the head
    with pytest.raises(RuntimeError, match="not on our head"):
        bpy.ops.perm.fit_curves(synchronous=True, model_path=tiny_model, steps=5)
    assert _state() == state


SHIPPED = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "assets", "models",
                       "perm_compact.safetensors")


def test_fit_to_curves_starts_from_the_nearest_style_of_the_shipped_model(addon):
    """Fit to Curves' default start (start_from_prior): the shipped model's prior centre nearest the groom, at the
    centre learning rate. A baked sample of the model, at a short budget: the fit from the nearest style ends
    nearer the groom than the same fit from the average haircut."""
    from perm_hair import hair
    src = _hair(SHIPPED, seed_theta=7, seed_beta=8, truncation=0.7, roots=2000, points=32)
    baked = hair.bake(src)
    errors = {}
    for start in (False, True):
        _activate(baked)
        before = set(bpy.data.objects)
        assert bpy.ops.perm.fit_curves(synchronous=True, model_path=SHIPPED, warmup_steps=5, steps=20,
                                       roots_per_step=1000, points=POINTS, start_from_prior=start) == {"FINISHED"}
        new = [o for o in bpy.data.objects if o not in before]
        fit = json.loads(new[0]["perm_fit"])
        assert fit["started_at_centre"] == start, fit
        errors[start] = (fit["initial_position_error"], fit["position_error"])
    assert errors[True][0] < errors[False][0] and errors[True][1] < errors[False][1], errors


def test_fit_to_image_raises_iou_from_the_start(addon, tmp_dir):
    """Fit to Image moves the hair toward another hairstyle's mask. On the shipped (trained) model: a random
    model's hairstyles all hang as near-mean strands, so no latent moves its silhouette measurably."""
    assert os.path.isfile(SHIPPED), "the shipped default model %s is missing" % SHIPPED
    _camera()
    mask = _target_mask(SHIPPED, tmp_dir)
    obj = _hair(SHIPPED)
    _activate(obj)
    th0, be0, r0 = _latents(obj)
    n_objects = len(bpy.data.objects)
    assert bpy.ops.perm.fit_image(image_path=mask, mask_path=mask, synchronous=True,
                                  warmup_steps=12, steps=4, learning_rate=0.03, orientation_weight=0.0,
                                  penetration=False) == {"FINISHED"}
    fit = json.loads(obj["perm_fit"])
    assert fit["initial"]["iou"] < 0.95, "the start must differ from the target: %s" % fit
    assert fit["best"]["total"] < fit["initial"]["total"], fit
    assert fit["best"]["iou"] > fit["initial"]["iou"] + 0.01, fit
    th, be, r = _latents(obj)
    assert not np.array_equal(th, th0) and np.array_equal(r, r0)
    assert len(bpy.data.objects) == n_objects


def test_fit_to_image_starts_from_the_best_style_of_the_shipped_model(addon, tmp_dir):
    """Fit to Image's default start (start_from_prior): the shipped model's prior centre whose render matches the
    mask best, at the centre learning rate. The mask of another of the model's samples, a short budget: from the
    best style the fit starts and ends nearer the mask (IoU) than the same fit from the hair as it was."""
    _camera()
    other = _hair(SHIPPED, seed_theta=2, seed_beta=9, truncation=0.7)
    _activate(other)
    out = os.path.join(tmp_dir, "target_sample")
    assert bpy.ops.perm.render_conditions(directory=out) == {"FINISHED"}
    bpy.data.objects.remove(other)
    mask = os.path.join(out, "mask.png")
    ious = {}
    for start in (False, True):
        obj = _hair(SHIPPED)
        _activate(obj)
        assert bpy.ops.perm.fit_image(image_path=mask, mask_path=mask, synchronous=True, warmup_steps=6, steps=6,
                                      orientation_weight=0.0, start_from_prior=start) == {"FINISHED"}
        fit = json.loads(obj["perm_fit"])
        assert fit["started_at_centre"] == start, fit
        ious[start] = (fit["initial"]["iou"], fit["best"]["iou"])
        bpy.data.objects.remove(obj)
    assert ious[True][0] > ious[False][0] + 0.05 and ious[True][1] > ious[False][1], ious


def test_fit_to_image_cancel_and_worker_thread_leave_the_scene_unchanged(addon, tiny_model, tmp_dir):
    _camera()
    mask = _target_mask(tiny_model, tmp_dir)
    obj = _hair(tiny_model)
    _activate(obj)
    state = _state()
    assert bpy.ops.perm.fit_image(image_path=mask, mask_path=mask, synchronous=True, steps=50,
                                  penetration=False, cancel_after=1) == {"CANCELLED"}
    assert _state() == state
    # The modal path's worker: the native fit in a thread (GIL released), Esc = cancel().
    from perm_hair import fit_ops
    from perm_hair.core import engine, fitting, model as core_model
    img = fit_ops.load_image(mask, "mask")
    cam = fit_ops.scene_camera(bpy.context, obj, 96, 96)
    m = core_model.get_model(tiny_model).model
    _, _, roots = _latents(obj)
    seen = []
    job = fitting.FitJob(lambda progress, cancel: fitting.fit_image(
        m, roots, cam, img[..., :3].copy(), fitting.mask_from(img, img), lambda f, t: (seen.append(f), progress(f, t)),
        cancel, warmup_steps=20, steps=200, sdf=False))
    job.start()
    while not seen and not job.done:
        job.join(0.01)
    job.cancel()
    assert job.join(60.0)
    assert job.error is None and job.cancelled and job.result["cancelled"]
    assert len(job.result["history"]) < 220
    assert _state() == state
    del engine  # (imported for the head cache only)


@pytest.mark.parametrize("case", ["no camera", "looking away", "empty mask", "wrong size", "not an image"])
def test_fit_to_image_errors_are_reports_and_change_nothing(addon, tiny_model, tmp_dir, case):
    from perm_hair.core import fitting
    obj = _hair(tiny_model)
    _activate(obj)
    good = np.zeros((96, 96), np.uint8)
    good[30:60, 20:70] = 255
    img = os.path.join(tmp_dir, "img.png")
    fitting.write_png(img, good)
    mask = img
    if case != "no camera":
        _camera(rotation=(np.pi / 2, 0.0, np.pi) if case == "looking away" else (np.pi / 2, 0.0, 0.0))
    if case == "empty mask":
        mask = fitting.write_png(os.path.join(tmp_dir, "empty.png"), np.zeros((96, 96), np.uint8))
    elif case == "wrong size":
        mask = fitting.write_png(os.path.join(tmp_dir, "small.png"), good[:50])
    elif case == "not an image":
        img = os.path.join(tmp_dir, "broken.png")
        open(img, "w").write("this is not a PNG")
    want = {"no camera": "camera", "looking away": "looks away|outside", "empty mask": "empty",
            "wrong size": "size", "not an image": "does not decode|broken.png"}[case]
    state = _state()
    with pytest.raises(RuntimeError, match=want):  # bpy.ops turns the ERROR report into this
        bpy.ops.perm.fit_image(image_path=img, mask_path=mask, synchronous=True, steps=1000)
    assert _state() == state


def test_parameter_files_round_trip_on_objects(addon, tiny_model, tmp_dir):
    from perm_hair import api
    a = _hair(tiny_model)
    b = _hair(tiny_model, seed_theta=8, seed_beta=9, root_seed=2)
    ta, ba, ra = _latents(a)
    _activate(a)
    js, npz = os.path.join(tmp_dir, "a.json"), os.path.join(tmp_dir, "a.npz")
    assert bpy.ops.perm.export_params(filepath=js) == {"FINISHED"}
    assert bpy.ops.perm.export_params(filepath=npz) == {"FINISHED"}
    saved = json.load(open(js))
    assert saved["config"] == "tiny" and saved["theta_seed"] == 3 and saved["model_id"]["config"] == "tiny"
    api.randomize(a, seed=1)
    assert not np.array_equal(_latents(a)[0], ta)
    assert bpy.ops.perm.import_params(filepath=js) == {"FINISHED"}
    t2, b2, r2 = _latents(a)
    assert np.array_equal(t2, ta) and np.array_equal(b2, ba) and np.array_equal(r2, ra)
    # The official layout into another object: its latents and roots become a's (roots through cm and back).
    _activate(b)
    assert bpy.ops.perm.import_params(filepath=npz) == {"FINISHED"}
    t3, b3, r3 = _latents(b)
    assert np.array_equal(t3, ta) and np.array_equal(b3, ba)
    np.testing.assert_allclose(r3, ra, atol=1e-6)
    from perm_hair import curves
    assert np.allclose(curves.get_positions(b)[::POINTS], r3, atol=1e-6), "the hair grows from the new roots"
    # Bad files are reports; the object keeps its latents.
    bad = os.path.join(tmp_dir, "bad.json")
    d = dict(saved)
    d.pop("beta")
    json.dump(d, open(bad, "w"))
    state = _state()
    with pytest.raises(RuntimeError, match="beta: missing"):
        bpy.ops.perm.import_params(filepath=bad)
    assert _state() == state


ASTRONAUT_CAMERA = os.path.join(os.path.dirname(SHIPPED), "..", "test_images", "astronaut_camera.json")


def test_import_camera_places_the_files_camera_relative_to_the_head(addon, tiny_model, tmp_dir):
    """perm.import_camera: the camera a fit sees from the new Blender camera is the file's, in the head's frame,
    wherever the head is; a bad file is a report naming it and adds nothing."""
    from perm_hair import fit_ops
    obj = _hair(tiny_model)
    head = obj.data.surface
    head.location = (0.4, -0.2, 1.1)
    head.rotation_euler = (0.0, 0.0, 0.6)
    bpy.context.view_layer.update()
    _activate(obj)
    assert bpy.ops.perm.import_camera(filepath=ASTRONAUT_CAMERA) == {"FINISHED"}
    want = perm.Camera.load(ASTRONAUT_CAMERA)
    sc = bpy.context.scene
    assert sc.camera is not None and sc.camera.name.startswith("astronaut_camera")
    assert (sc.render.resolution_x, sc.render.resolution_y) == (want.width, want.height)
    got = fit_ops.scene_camera(bpy.context, head)
    np.testing.assert_allclose(np.asarray(got.R), np.asarray(want.R), atol=1e-5)
    np.testing.assert_allclose(np.asarray(got.t), np.asarray(want.t), atol=1e-5)
    assert got.fx == pytest.approx(want.fx, rel=1e-5) and got.cx == pytest.approx(want.cx, abs=1e-3)
    assert got.cy == pytest.approx(want.cy, abs=1e-3)
    n = len(bpy.data.objects)
    bad = os.path.join(tmp_dir, "bad_camera.json")
    with open(bad, "w") as f:
        json.dump({"width": 64, "height": 64, "fx": -3, "fy": 10, "cx": 32, "cy": 32,
                   "location": [0, -1, 0], "look_at": [0, 0, 0]}, f)
    with pytest.raises(RuntimeError, match="bad_camera.json.*fx"):
        bpy.ops.perm.import_camera(filepath=bad)
    assert len(bpy.data.objects) == n


def test_a_headless_fit_prints_progress_and_stops_at_its_time_limit(addon, tiny_model, capfd):
    from perm_hair import hair
    baked = hair.bake(_hair(tiny_model))
    _activate(baked)
    state = _state()
    import time
    t0 = time.monotonic()
    assert bpy.ops.perm.fit_curves(synchronous=True, model_path=tiny_model, warmup_steps=0, steps=100000,
                                   roots_per_step=200, time_limit=2.0) == {"CANCELLED"}
    assert time.monotonic() - t0 < 60
    out = capfd.readouterr().out
    assert "time limit of 2 s reached" in out and "time limit reached; nothing was changed" in out, out[-2000:]
    assert [l for l in out.splitlines() if l.startswith("Fit to Curves") and "%" in l and "step" in l], out[-2000:]
    assert _state() == state
