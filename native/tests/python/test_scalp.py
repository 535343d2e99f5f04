"""Scalp bindings: the spherical map against a numpy reference of PERM_REFERENCE §5.2/§5.3, ray casting,
signed distance, roots, mask, and the committed head assets."""
import os
import subprocess

import numpy as np
import pytest

import perm

ASSETS = os.environ.get("PERM_ASSETS_DIR", os.path.join(os.path.dirname(__file__), "../../../assets"))
HEAD_DIR = os.path.join(ASSETS, "head")


@pytest.fixture(scope="module")
def head():
    return perm.Head.load(HEAD_DIR)


def ref_cartesian_to_spherical(x, c):
    """§5.2 in the official axes; ours -> official is (X, Z, -Y)."""
    q = (x - c).astype(np.float64)
    q = np.stack([q[:, 0], q[:, 2], -q[:, 1]], axis=1)
    w = np.linalg.norm(q, axis=1)
    p = q / (w[:, None] + 1e-7)
    u = np.arccos(p[:, 0] / np.sqrt(p[:, 0] ** 2 + (p[:, 1] + 1) ** 2)) / np.pi
    v = np.arccos(p[:, 2] / np.sqrt(p[:, 2] ** 2 + (p[:, 1] + 1) ** 2)) / np.pi
    return np.stack([u, v, w], axis=1)


def ref_spherical_to_cartesian(uvw, c):
    a = 1 / np.tan(np.pi * uvw[:, 0].astype(np.float64))
    b = 1 / np.tan(np.pi * uvw[:, 1].astype(np.float64))
    h = 2 / (a * a + b * b + 1)
    p = np.stack([h * a, h - 1, h * b], axis=1)
    ours = np.stack([p[:, 0], -p[:, 2], p[:, 1]], axis=1)
    return c + uvw[:, 2:3] * ours


def test_spherical_map_matches_numpy_reference(head):
    rng = np.random.default_rng(0)
    c = np.array(head.centroid, np.float32)
    x = (c + rng.uniform(-0.1, 0.1, (2000, 3)) * [1, 1, 0.5] + [0, 0, 0.06]).astype(np.float32)
    uvw = perm.scalp.cartesian_to_spherical(x, c)
    assert uvw.shape == (2000, 3) and uvw.dtype == np.float32
    np.testing.assert_allclose(uvw, ref_cartesian_to_spherical(x, c), atol=2e-6)
    back = perm.scalp.spherical_to_cartesian(uvw, c)
    np.testing.assert_allclose(back, ref_spherical_to_cartesian(uvw.astype(np.float64), c), atol=2e-6)
    np.testing.assert_allclose(back, x, atol=3e-6)


def test_rescale_and_texels():
    b = perm.scalp.OFFICIAL_SCALP_BOUNDS
    uv = np.array([[0.1870, 0.4011], [0.8018, 0.8047], [0.0, 1.0]], np.float32)
    np.testing.assert_allclose(perm.scalp.rescale_uv(uv, b), [[0, 0], [1, 1], [0, 1]], atol=1e-6)
    np.testing.assert_allclose(perm.scalp.unrescale_uv(np.array([[0.5, 0.5]], np.float32), b),
                               [[0.1870 + 0.5 * 0.6148, 0.4011 + 0.5 * 0.4036]], atol=1e-6)
    assert perm.scalp.uv_to_texel(0.398571, 256) == 102 and perm.scalp.texel_to_uv(255, 256) == 1.0


def test_uv_ray_cast_round_trip_and_misses(head):
    pos, nrm, _ = head.sample_roots(400, seed=5)
    uvw = head.cartesian_to_spherical(pos)
    pts, hit = head.spherical_to_cartesian(uvw[:, :2])
    assert hit.all()
    np.testing.assert_allclose(pts, pos, atol=3e-5)
    pts, hit = head.spherical_to_cartesian(np.array([[0.0, 0.5]], np.float32))
    assert not hit[0] and np.isnan(pts[0]).all()


def test_raycast_and_signed_distance(head):
    o = np.zeros((3, 3), np.float32)
    d = np.array([[0, 0, 1], [0, -1, 0], [1, 0, 0]], np.float32)
    t, face = head.raycast(o, d)
    assert (face >= 0).all()
    assert 0.12 < t[0] < 0.14  # top of the head above the tragions
    pts = np.array([[0, 0, 0.05], [0, 0, 0.5]], np.float32)
    sd = head.signed_distance(pts)
    assert sd[0] < 0 < sd[1]
    np.testing.assert_allclose(head.signed_distance(pts, exact=False), sd, atol=2e-3)
    q, dist, f = head.closest_point(pts)
    np.testing.assert_allclose(np.abs(sd), dist, atol=1e-6)


def test_roots_count_determinism_poisson(head):
    a, na, _ = head.sample_roots(1000, seed=1)
    b, _, _ = head.sample_roots(1000, seed=1)
    assert a.shape == (1000, 3) and np.array_equal(a, b)
    np.testing.assert_allclose(np.linalg.norm(na, axis=1), 1, atol=1e-4)
    _, dist, f = head.closest_point(a)
    assert dist.max() < 1e-6 and (f < head.num_scalp_faces).all()
    p, _, spacing = head.sample_roots(1500, seed=2, poisson=True)
    dmin = min(np.sort(np.linalg.norm(p[i + 1:] - p[i], axis=1))[0] for i in range(len(p) - 1))
    assert spacing > 0 and dmin >= spacing * 0.9999


def test_mask_symmetric_and_matches_asset(head):
    m = head.scalp_mask(256)
    assert m.shape == (256, 256) and m.dtype == np.uint8
    assert np.array_equal(m, m[:, ::-1])
    assert 0.5 < (m == 255).mean() < 0.95


def test_committed_assets_match_generator(head):
    fresh = perm.Head.generate()
    assert np.array_equal(fresh.vertices, head.vertices)
    assert np.array_equal(fresh.faces, head.faces)
    assert fresh.scalp_bounds == head.scalp_bounds
    m = fresh.measure()
    assert 0.055 <= m["scalp_area"] <= 0.070


def test_cli_roots(tmp_path):
    cli = os.environ.get("PERM_CLI")
    if not cli:
        pytest.skip("PERM_CLI not set")
    out = tmp_path / "r.txt"
    subprocess.run([cli, "roots", "--count", "100", "--seed", "3", "--head", HEAD_DIR, "--out", str(out)], check=True)
    lines = out.read_text().split("\n")
    assert int(lines[0]) == 100 and len([l for l in lines[1:] if l]) == 200
    r = subprocess.run([cli, "roots", "--count", "0", "--head", HEAD_DIR, "--out", str(out)], capture_output=True,
                       text=True)
    assert r.returncode != 0 and "count" in r.stderr
