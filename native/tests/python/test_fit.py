"""Image side of fitting from Python: camera, orientation maps, soft rasteriser (gradient vs finite
differences), condition renders, point fitting, and the CLI commands with their input errors."""
import json
import os
import struct
import subprocess
import zlib

import numpy as np
import pytest

import perm


def front_camera(size=64, fov=35.0):
    return perm.Camera.look_at([0, -0.7, 0.0], [0, 0, 0.0], [0, 0, 1], fov, size, size)


def cap_groom(count=150, points=12, length=0.14, swing=0.7, seed=7):
    """Strands from roots on a 9 cm sphere cap, falling outward and down (metres, our frame)."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(0, 2 * np.pi, count)
    el = rng.uniform(0.3, 1.4, count)
    n = np.stack([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)], 1)
    a = np.linspace(0, 1, points)[None, :, None]
    scale = np.array([1, 1, 0.3])[None, None, :]
    p = n[:, None, :] * (0.09 + 0.02 * a + length * a * (1 - swing) * scale)
    p[..., 2] -= length * a[..., 0] ** 2 * swing
    return perm.Strands.from_array(p.astype(np.float32))


def test_camera_projection_convention_and_json(tmp_path):
    cam = front_camera(64)
    uv, depth, valid, J = cam.project(np.array([[0, 0, 0], [0.05, 0, 0], [0, 0, 0.05], [0, -1, 0]], np.float32),
                                      jacobian=True)
    assert valid.tolist() == [True, True, True, False]
    assert np.allclose(uv[0], [32, 32], atol=1e-3) and abs(depth[0] - 0.7) < 1e-5
    assert uv[1, 0] > 32, "world +X is image right seen from the front"
    assert uv[2, 1] < 32, "world +Z is image up (v grows downward)"
    # Jacobian against central differences.
    x = np.array([[0.02, 0.01, 0.03]], np.float32)
    _, _, _, Jx = cam.project(x, jacobian=True)
    for k in range(3):
        h = np.zeros((1, 3), np.float32)
        h[0, k] = 1e-4
        fd = (cam.project(x + h)[0] - cam.project(x - h)[0]) / 2e-4
        assert np.allclose(Jx[0, :, k], fd[0], rtol=1e-2, atol=0.05)
    path = tmp_path / "cam.json"
    cam.save(str(path))
    back = perm.Camera.load(str(path))
    assert np.allclose(back.R, cam.R, atol=1e-6) and abs(back.fx - cam.fx) < 1e-3
    # Blender camera: rotation (90 deg, 0, 0) looks along +Y.
    b = perm.Camera.from_blender([0, -0.7, 0], [np.pi / 2, 0, 0], 50, 36, 64, 64)
    assert np.allclose(b.forward, [0, 1, 0], atol=1e-6)
    with pytest.raises(ValueError, match="unknown field"):
        perm.Camera.from_json('{"width": 4, "height": 4, "fov": 30}')
    with pytest.raises(ValueError, match="looks away from the head"):
        perm.Camera.look_at([0, -0.7, 0], [0, -2, 0]).check_in_view([-0.1, -0.1, -0.1], [0.1, 0.1, 0.1])


def test_orientation_map_on_stripes_and_noise():
    h, w = 64, 80
    y, x = np.mgrid[0:h, 0:w] + 0.5
    for deg in (10.0, 65.0, 140.0):
        th = np.radians(deg)
        img = 0.5 + 0.5 * np.cos(2 * np.pi * (-np.sin(th) * x + np.cos(th) * y) / 6.0)
        phi, conf = perm.fit.orientation_map(img.astype(np.float32), wavelengths=[4, 8])
        d = np.abs(phi[12:-12, 12:-12] - th) % np.pi
        err = np.degrees(np.minimum(d, np.pi - d))
        assert np.median(err) < 1.5, (deg, np.median(err))
        assert conf[12:-12, 12:-12].mean() > 0.5
    noise = np.random.default_rng(0).integers(0, 256, (h, w), dtype=np.uint8)
    _, cn = perm.fit.orientation_map(noise, wavelengths=[4, 8])
    assert cn.mean() < 0.6 * conf.mean()
    view = perm.fit.orientation_image(phi, conf)
    assert view.shape == (h, w, 3) and view.dtype == np.uint8


def test_rasterizer_gradient_matches_finite_differences():
    cam = front_camera(40, fov=30)
    s = cap_groom(count=6, points=6, length=0.08)
    rng = np.random.default_rng(3)
    wa = rng.uniform(-1, 1, (40, 40)).astype(np.float32)
    wo = rng.uniform(-1, 1, (40, 40, 2)).astype(np.float32)

    def loss(strands):
        r = perm.fit.rasterize(strands, cam, radius_px=2.0)
        return float((wa * r["alpha"]).sum(dtype=np.float64) + (wo * r["orientation"]).sum(dtype=np.float64))

    g = perm.fit.rasterize_backward(s, cam, grad_alpha=wa, grad_orientation=wo, radius_px=2.0)
    assert g.shape == (s.num_points, 3)
    direction = rng.uniform(-1, 1, g.shape).astype(np.float32)
    direction[::6] = 0  # the roots are behind the cap from this side or not; keep the check general
    h = 2e-5
    sp, sm = s.copy(), s.copy()
    sp.points[:] += h * direction
    sm.points[:] -= h * direction
    fd = (loss(sp) - loss(sm)) / (2 * h)
    an = float((g * direction).sum())
    assert abs(fd) > 1e-2
    assert abs(an - fd) < 0.02 * abs(fd) + 1e-3, (an, fd)


def test_mask_losses_and_render_conditions():
    cam = front_camera(64)
    s = cap_groom()
    r = perm.fit.rasterize(s, cam)
    assert r["alpha"].shape == (64, 64) and r["orientation"].shape == (64, 64, 2)
    target = (r["alpha"] > 0.5).astype(np.float32)
    loss, grad = perm.fit.mask_iou_loss(r["alpha"], target)
    assert 0 <= loss < 0.5 and grad.shape == (64, 64)
    cond = perm.fit.render_conditions(s, cam)
    for key in ("mask", "depth", "lines"):
        assert cond[key].shape == (64, 64) and cond[key].dtype == np.uint8
        assert (cond[key] > 127).sum() > 50, key
    assert cond["orientation"].shape == (64, 64, 3)
    assert cond["depth_far"] > cond["depth_near"] > 0.5


def test_fit_points_recovers_mask_and_can_cancel():
    cam = front_camera(64, fov=40)
    truth = cap_groom(count=120, points=10, length=0.14, swing=0.7)
    target = (perm.fit.rasterize(truth, cam)["alpha"] > 0.5).astype(np.float32)
    init = cap_groom(count=120, points=10, length=0.08, swing=0.1)
    seen = []
    fitted, best, history, cancelled = perm.fit.fit_points(init, cam, target, iterations=80, lr=2e-3,
                                                       length_weight=0.05, progress=lambda i, n, t: seen.append(t["iou"]))
    assert not cancelled and len(history) == 81 and len(seen) == 81
    assert history[0]["iou"] < 0.75 and best["iou"] >= 0.9, (history[0]["iou"], best["iou"])
    assert np.array_equal(fitted.points[::10], init.points[::10]), "roots stay fixed"
    _, _, history, cancelled = perm.fit.fit_points(init, cam, target, iterations=80, progress=lambda i, n, t: i < 2)
    assert cancelled and len(history) == 3


def png_bytes(arr):
    """Minimal PNG writer for test inputs (uint8 (H, W) or (H, W, C))."""
    a = np.ascontiguousarray(arr, np.uint8)
    h, w = a.shape[:2]
    c = 1 if a.ndim == 2 else a.shape[2]
    ctype = {1: 0, 2: 4, 3: 2, 4: 6}[c]
    raw = b"".join(b"\x00" + a[i].tobytes() for i in range(h))

    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, ctype, 0, 0, 0)) +
            chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def run(cli, *args):
    return subprocess.run([cli, *map(str, args)], capture_output=True, text=True, timeout=120)


def test_cli_render_conditions_orientation_map_and_errors(perm_cli, tmp_path, assets_dir):
    cam_path = tmp_path / "cam.json"
    r = run(perm_cli, "camera", "--width", 96, "--height", 96, "--out", cam_path)
    assert r.returncode == 0, r.stderr
    hair = tmp_path / "hair.ply"
    r = run(perm_cli, "groom", "sample", "--seed", 3, "--family", "bob", "--roots", 800, "--points", 32, "--out", hair)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "cond"
    r = run(perm_cli, "render-conditions", hair, "--camera", cam_path, "--out", out)
    assert r.returncode == 0, r.stderr
    for name in ("mask", "depth", "lines", "orientation"):
        assert (out / f"{name}.png").stat().st_size > 100
    r = run(perm_cli, "orientation-map", out / "lines.png", "--out", tmp_path / "o.png", "--npy", tmp_path / "o.npy",
            "--wavelengths", "4,8")
    assert r.returncode == 0, r.stderr
    arr = np.load(tmp_path / "o.npy")
    assert arr.shape == (96, 96, 2) and arr.dtype == np.float32 and (arr[..., 0] < np.pi).all()

    # Inputs that must fail fast with a clear message.
    img = np.zeros((96, 96, 4), np.uint8)
    img[30:60, 30:60, 3] = 255
    (tmp_path / "img.png").write_bytes(png_bytes(img))
    (tmp_path / "small.png").write_bytes(png_bytes(np.full((10, 10), 255, np.uint8)))
    (tmp_path / "empty.png").write_bytes(png_bytes(np.zeros((96, 96), np.uint8)))
    (tmp_path / "photo.jpg").write_bytes(b"\xff\xd8\xff\xe0\x00\x10JFIF")
    away = tmp_path / "away.json"
    away.write_text(json.dumps({"width": 96, "height": 96, "fov_deg": 30, "location": [0, -0.75, 0],
                                "look_at": [0, -2, 0]}))
    base = ["fit-image", tmp_path / "img.png", "--init", hair, "--out", tmp_path / "fit.ply", "--iterations", 1]
    cases = [
        (["--camera", cam_path, "--mask", tmp_path / "small.png"], "mask is 10x10"),
        (["--camera", cam_path, "--mask", tmp_path / "empty.png"], "empty"),
        (["--camera", away], "looks away from the head"),
    ]
    for extra, message in cases:
        r = run(perm_cli, *base, *extra)
        assert r.returncode != 0 and message in r.stderr, (extra, r.stderr)
    r = run(perm_cli, "fit-image", tmp_path / "photo.jpg", "--camera", cam_path, "--init", hair, "--out",
            tmp_path / "fit.ply")
    assert r.returncode != 0 and "JPEG" in r.stderr, r.stderr
    bad = tmp_path / "bad.json"
    bad.write_text('{"width": 96, "height": 96, "fov_deg": 30}')
    r = run(perm_cli, "render-conditions", hair, "--camera", bad, "--out", out)
    assert r.returncode != 0 and "bad.json" in r.stderr, r.stderr
