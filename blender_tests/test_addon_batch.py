"""The batch script's outputs and a Cycles render of Perm hair through the headless API."""
import json
import os

import bpy
import numpy as np
import pytest

import perm


def test_batch_writes_blend_hair_params_and_render(addon, tmp_dir, capsys):
    from perm_hair import batch
    out = tmp_dir / "batch"
    code = batch.main(["--seeds", "3-4", "--out", str(out), "--roots", "1000", "--points", "8",
                       "--render", "--samples", "1", "--size", "48"])
    assert code == 0
    text = capsys.readouterr().out
    assert "[1/2] seed 3" in text and "[2/2] seed 4" in text and "summary: 2 of 2 styles" in text
    pts = []
    for seed in (3, 4):
        stem = out / ("style_%05d" % seed)
        for ext in (".blend", ".ply", ".json", ".png"):
            assert (stem.parent / (stem.name + ext)).stat().st_size > 0, ext
        info = json.loads((stem.parent / (stem.name + ".json")).read_text())
        assert info["seed"] == seed and info["params"]["seed_theta"] == seed and info["params"]["roots"] == 1000
        assert info["params"]["beta_rule"] is True
        s = perm.io.read_hair(str(stem) + ".ply")
        assert s.num_strands == 1000 and s.num_points == 8000
        pts.append(np.asarray(s.points))
    assert np.abs(pts[0] - pts[1]).max() > 1e-4, "different seeds, different hair"
    # The .blend holds the Perm hair with its latents.
    bpy.ops.wm.open_mainfile(filepath=str(out / "style_00003.blend"))
    obj = bpy.data.objects["Perm Hair"]
    assert obj["perm_hair"] == 1 and len(obj["perm_theta"]) > 0


def test_batch_rejects_bad_arguments(addon, tmp_dir, capsys):
    from perm_hair import batch
    assert batch.main(["--seeds", "9-2", "--out", str(tmp_dir)]) == 2
    assert "backwards" in capsys.readouterr().err
    assert batch.main(["--seeds", "x", "--out", str(tmp_dir)]) == 2
    assert batch.parse_seeds("1,3-5") == [1, 3, 4, 5]
    assert batch.parse_args(["--seeds", "1", "--out", "x"]).beta_rule is True
    assert batch.parse_args(["--seeds", "1", "--out", "x", "--no-beta-rule"]).beta_rule is False


def test_cycles_render_of_perm_hair_has_hair_where_the_hair_is(addon, tmp_dir):
    # Front orthographic view of hair alone on a black world, Principled Hair lit by a sun from the
    # camera's side: lit pixels must exist and lie inside the hair's projected bounds.
    from perm_hair import api, curves
    obj = api.generate(seed_theta=2, seed_beta=2, roots=1000, points=8, radius=0.001)
    obj.parent.hide_render = True
    cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
    cam.data.type = "ORTHO"
    cam.data.ortho_scale = 0.6
    cam.location = (0.0, -1.0, 0.0)
    cam.rotation_euler = (np.pi / 2, 0.0, 0.0)
    bpy.context.scene.collection.objects.link(cam)
    path = str(tmp_dir / "hair.png")
    light = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
    light.data.energy = 5.0
    light.rotation_euler = (np.pi / 2, 0.0, 0.0)  # shining along +Y, from the camera's side
    bpy.context.scene.collection.objects.link(light)
    api.render(path, samples=4, size=48, camera=cam, background=(0.0, 0.0, 0.0))
    img = bpy.data.images.load(path)
    px = np.array(img.pixels[:], np.float32).reshape(48, 48, 4)[::-1]
    lit = px[..., :3].max(-1) > 0.08
    assert lit.sum() > 20, "no hair pixels"
    p = curves.get_positions(obj)
    col = (p[:, 0] / 0.6 + 0.5) * 48
    row = (0.5 - p[:, 2] / 0.6) * 48
    rows, cols = np.nonzero(lit)
    assert cols.min() >= col.min() - 2 and cols.max() <= col.max() + 2
    assert rows.min() >= row.min() - 2 and rows.max() <= row.max() + 2
