"""Hair on any head from Python and the CLI: perm.UserHead, Model.generate_points_on, perm head fit."""
import subprocess

import numpy as np
import pytest

import perm


@pytest.fixture(scope="module")
def our_head():
    return perm.default_head()


def _head_arrays(head):
    return (np.asarray(head.vertices, np.float32).reshape(-1, 3), np.asarray(head.faces, np.int32).reshape(-1, 3))


def _yup_cm(V):
    """Our head as a Y-up, centimetre mesh turned by 40 degrees: (x, y, z) -> 100 (x', z, -y')."""
    a = np.radians(40)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]], np.float32)
    P = V @ R.T
    return np.ascontiguousarray(np.stack([P[:, 0], P[:, 2], -P[:, 1]], 1) * 100, np.float32)


def test_generate_points_on_a_user_head_puts_the_roots_on_it_and_the_hair_in_its_frame(our_head, tmp_path):
    V, F = _head_arrays(our_head)
    U = _yup_cm(V)
    stages = []
    uh = perm.UserHead.fit(U, F, our_head, progress=lambda stage, done: stages.append(stage) or True)
    reg = uh.registration
    assert (reg["units"], reg["up"]) == ("cm", "y") and abs(reg["scale"] - 100) < 1, reg["text"]
    assert "orientation" in stages and stages[-1] == "done"
    roots, normals = uh.sample_roots(800, 2)
    model = perm.Model.load(perm.default_model_path())
    theta, beta = model.sample(seed=2, truncation=0.7)
    pts, report = model.generate_points_on(uh, theta, beta, roots, 16)
    assert pts.shape == (800, 16, 3)
    np.testing.assert_allclose(pts[:, 0], roots, atol=1e-4)  # cm
    # The same hair on our head, turned into the user's frame by hand, is where the user head's hair is.
    ours, _ = model.generate_points(theta, beta, uh.template_roots(roots), 16)
    a = np.radians(40)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    P = ours.reshape(-1, 3) @ R.T
    by_hand = (np.stack([P[:, 0], P[:, 2], -P[:, 1]], 1) * 100).reshape(pts.shape)
    far = np.linalg.norm(by_hand - by_hand[:, :1], axis=2) > 1.0  # points > 1 cm from their root (no push-out)
    assert np.median(np.linalg.norm(pts - by_hand, axis=2)[far]) < 0.05, "cm"
    # A cancelled fit raises; a directory round trip keeps everything.
    with pytest.raises(RuntimeError, match="cancelled"):
        perm.UserHead.fit(U, F, our_head, progress=lambda stage, done: False)
    uh.save(str(tmp_path / "h"))
    back = perm.UserHead.load(str(tmp_path / "h"), our_head)
    np.testing.assert_array_equal(back.sample_roots(800, 2)[0], roots)


def test_bad_meshes_are_value_errors_naming_the_problem(our_head):
    V, F = _head_arrays(our_head)
    with pytest.raises(ValueError, match="cannot be a head"):
        perm.UserHead.fit(V[:3], F[:1] * 0 + [0, 1, 2], our_head)
    bad = V.copy()
    bad[3, 1] = np.inf
    with pytest.raises(ValueError, match="not finite"):
        perm.UserHead.fit(bad, F, our_head)
    with pytest.raises(ValueError, match="units"):
        perm.UserHead.fit(V, F, our_head, units="inch")


def test_cli_head_fit_then_generate_and_fit3d_on_the_user_head(our_head, tmp_path, perm_cli, assets_dir):
    V, F = _head_arrays(our_head)
    U = _yup_cm(V)
    obj = tmp_path / "customer.obj"
    with open(obj, "w") as f:
        f.writelines("v %.6f %.6f %.6f\n" % tuple(v) for v in U)
        f.writelines("f %d %d %d\n" % tuple(t + 1) for t in F)
    out = subprocess.run([perm_cli, "head", "fit", str(obj), "--out-dir", str(tmp_path / "hd")], capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "units cm, up +y" in out.stdout
    model = str(assets_dir / "models" / "perm_compact.safetensors")
    hair = tmp_path / "hair.data"
    out = subprocess.run([perm_cli, "generate", model, "--head", str(tmp_path / "hd"), "--seed", "4", "--roots", "2000",
                          "--out", str(hair)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    s = perm.io.read_hair(str(hair))
    pts = np.asarray(s.points).reshape(-1, 3)
    assert pts[:, 1].min() < -10, "Y-up, centimetres: the hair hangs down along -y by tens of units"
    out = subprocess.run([perm_cli, "fit3d", str(hair), "--model", model, "--head", str(tmp_path / "hd"), "--params",
                          str(tmp_path / "p.json"), "--warmup", "2", "--steps", "4"], capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr
    assert "on the user head: position error" in out.stdout
    bad = tmp_path / "plane.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    out = subprocess.run([perm_cli, "head", "fit", str(bad), "--out-dir", str(tmp_path / "nope")], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode != 0 and "cannot be a head" in out.stderr
    assert not (tmp_path / "nope").exists(), "a refused mesh must not leave a directory behind"


def test_render_conditions_hide_hair_behind_a_user_head_in_its_frame(our_head):
    """perm.fit.render_conditions takes a perm.UserHead as the occluder: hair behind the user's mesh (its frame and
    units) is hidden exactly as behind our head in ours."""
    V, F = _head_arrays(our_head)
    uh = perm.UserHead.fit(V * 100.0, F, our_head)  # our head in centimetres
    model = perm.Model.load(perm.default_model_path())
    roots, _ = uh.sample_roots(3000, 4)
    theta, beta = model.sample(seed=4, truncation=0.7)
    pts, _ = model.generate_points_on(uh, theta, beta, roots, 24)
    offsets = np.arange(0, 3000 * 24 + 1, 24, dtype=np.int32)
    on_user = perm.Strands(np.ascontiguousarray(pts.reshape(-1, 3)), offsets)
    ours = perm.Strands(np.ascontiguousarray(pts.reshape(-1, 3) / 100.0), offsets)
    cam_cm = perm.Camera.look_at([0.0, -75.0, 5.0], [0.0, 0.0, 5.0], [0, 0, 1], 32.0, 96, 96)
    cam_m = perm.Camera.look_at([0.0, -0.75, 0.05], [0.0, 0.0, 0.05], [0, 0, 1], 32.0, 96, 96)
    hidden = perm.fit.render_conditions(on_user, cam_cm, head=uh)["mask"] > 127
    bare = perm.fit.render_conditions(on_user, cam_cm)["mask"] > 127
    reference = perm.fit.render_conditions(ours, cam_m, head=our_head)["mask"] > 127
    assert bare.sum() > hidden.sum() + 30, "the user head must hide the hair behind it"
    assert (hidden & reference).sum() / (hidden | reference).sum() > 0.97
    with pytest.raises(TypeError, match="perm.Head, a perm.UserHead or None"):
        perm.fit.render_conditions(on_user, cam_cm, head="head")
