"""Strands ↔ numpy without copies, and the paper's metrics against an independent numpy reference."""
import numpy as np
import pytest

import perm


def wavy(count, n=100, seed=0):
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, n, dtype=np.float64)[None, :]
    amp = rng.uniform(0.002, 0.02, (count, 1))
    freq = rng.uniform(1, 8, (count, 1))
    length = rng.uniform(0.05, 0.4, (count, 1))
    x = amp * np.sin(2 * np.pi * freq * t)
    y = amp * np.cos(2 * np.pi * freq * t) - amp
    z = -length * t
    return np.stack([x, y, z], -1).astype(np.float32)


def test_points_and_offsets_are_zero_copy_views():
    arr = wavy(5, 20)
    s = perm.Strands.from_array(arr)
    pts = s.points
    assert pts.dtype == np.float32 and pts.flags.c_contiguous and pts.shape == (100, 3)
    pts[0, 0] = 42.0  # writing through the view changes the strands themselves
    assert s.points[0, 0] == 42.0
    assert s.as_array()[0, 0, 0] == 42.0
    assert list(s.offsets) == [0, 20, 40, 60, 80, 100]
    del s  # the view keeps the owner alive
    assert pts[0, 0] == 42.0


def test_python_cannot_break_the_offsets_invariant():
    """offsets is read-only: the native code trusts validated offsets, and a value written from Python used to
    crash strand_lengths, as_array and the losses (issue 30, class 1)."""
    s = perm.Strands(np.zeros((4, 3), np.float32), np.array([0, 4]))
    off = s.offsets
    assert not off.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        off[1] = 2 ** 30
    with pytest.raises(ValueError):
        off.setflags(write=True)  # numpy refuses: the view does not own its memory
    with pytest.raises(ValueError):
        np.asarray(s.offsets)[1] = 3
    assert list(s.offsets) == [0, 4] and perm.hair.lengths(s)[0] == 0.0


def test_constructor_validates_offsets():
    with pytest.raises(ValueError, match="offsets"):
        perm.Strands(np.zeros((4, 3), np.float32), np.array([0, 3, 2, 4]))
    with pytest.raises(ValueError, match="points"):
        perm.Strands(np.zeros((4, 3), np.float32), np.array([0, 2, 5]))


def curvature_ref(p, eps=1e-13):
    a = p[:, :-2] - p[:, 2:]
    b = p[:, 1:-1] - p[:, 2:]
    num = 2 * np.linalg.norm(np.cross(a, b), axis=-1)
    return num / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1) * np.linalg.norm(a - b, axis=-1) + eps)


def test_metrics_match_numpy_reference():
    a, b = wavy(50, seed=1).astype(np.float64), wavy(50, seed=2).astype(np.float64)
    sa, sb = perm.Strands.from_array(a), perm.Strands.from_array(b)
    pos_ref = np.linalg.norm(a - b, axis=-1).mean()
    cur_ref = np.abs(curvature_ref(a) - curvature_ref(b)).mean()
    assert perm.hair.position_error(sa, sb) == pytest.approx(pos_ref, rel=1e-5)
    assert perm.hair.curvature_error(sa, sb) == pytest.approx(cur_ref, rel=1e-3)


def test_geo_loss_matches_numpy_reference():
    a, b = wavy(20, seed=3).astype(np.float64), wavy(20, seed=4).astype(np.float64)
    da, db = np.diff(a, axis=1), np.diff(b, axis=1)
    ua = da / np.linalg.norm(da, axis=-1, keepdims=True)
    ub = db / np.linalg.norm(db, axis=-1, keepdims=True)
    pos = np.abs(a - b).mean()
    rot = (1 - (ua * ub).sum(-1)).mean()
    ba = np.linalg.norm(np.cross(ua[:, 1:], ua[:, :-1]), axis=-1)
    bb = np.linalg.norm(np.cross(ub[:, 1:], ub[:, :-1]), axis=-1)
    cur = np.abs(ba - bb).mean()
    got = perm.hair.geo_loss(perm.Strands.from_array(a), perm.Strands.from_array(b))
    assert got["pos"] == pytest.approx(pos, rel=1e-5)
    assert got["rot"] == pytest.approx(rot, rel=1e-3)
    assert got["cur"] == pytest.approx(cur, rel=1e-3)
    assert got["grad"].shape == (a.shape[0] * a.shape[1], 3)


def test_resample_and_sanitize_report():
    arr = wavy(3, 17)
    s = perm.Strands.from_array(arr)
    r = perm.hair.resample(s, 100)
    assert r.uniform_size == 100
    np.testing.assert_array_equal(r.as_array()[:, 0], arr[:, 0])
    np.testing.assert_array_equal(r.as_array()[:, -1], arr[:, -1])
    pts = np.concatenate([arr.reshape(-1, 3), np.full((1, 3), np.nan, np.float32), np.zeros((2, 3), np.float32)])
    bad = perm.Strands(pts, np.array([0, 17, 34, 51, 52, 54]))
    clean, report = perm.hair.sanitize(bad)
    assert clean.num_strands == 3
    assert report.dropped_too_few_points == 1 and report.dropped_zero_length == 1
