"""perm.StrandCodec and perm.read/write_safetensors against independent numpy references.

The references follow PERM_REFERENCE §2 directly (np.fft.rfft/irfft with norm='ortho', the [50, 6]
Re|Im layout, plain dot products) and never call perm to compute an expected value.
"""
import json
import os
import struct
import subprocess

import numpy as np
import pytest

import perm

N = 100


# ---- independent references -------------------------------------------------------------------------

def ref_features(points):
    """(C, 100, 3) strands -> (C, 50, 6) features: ortho rfft of the 99 root-relative points."""
    rel = points[:, 1:, :].astype(np.float64) - points[:, :1, :]
    X = np.fft.rfft(rel, n=99, axis=1, norm="ortho")
    return np.concatenate([X.real, X.imag], axis=-1)


def ref_encode(points, mean, blend):
    F = ref_features(points) - mean
    return F.reshape(len(F), -1) @ blend.reshape(len(blend), -1).astype(np.float64).T


def ref_decode(coeffs, roots, mean, blend):
    k = coeffs.shape[1]
    F = mean.astype(np.float64) + np.einsum("ck,kfj->cfj", coeffs.astype(np.float64), blend[:k].astype(np.float64))
    rel = np.fft.irfft(F[..., :3] + 1j * F[..., 3:], n=99, axis=1, norm="ortho")
    rel = np.concatenate([np.zeros((len(rel), 1, 3)), rel], axis=1)
    return rel + roots[:, None, :]


def ref_position_error(a, b):
    return float(np.linalg.norm(a - b, axis=-1).mean())


def ref_resample(points, n=N):
    """Arc-length resampling of (C, M, 3) strands to n points (root and tip kept)."""
    out = np.empty((len(points), n, 3))
    for i, p in enumerate(points.astype(np.float64)):
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        u = np.linspace(0.0, s[-1], n)
        out[i] = np.stack([np.interp(u, s, p[:, a]) for a in range(3)], axis=1)
    return out


def synthetic_hair(count, seed):
    """Helices and waves of varying radius, frequency and length, (count, 100, 3) float32, metres."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, N)[None, :]
    length = 0.05 + 0.3 * rng.random((count, 1))
    radius = 0.002 + 0.02 * rng.random((count, 1))
    turns = 0.5 + 8.0 * rng.random((count, 1))
    phase = 2 * np.pi * rng.random((count, 1))
    tilt = 0.5 * (rng.random((count, 1)) - 0.5)
    wave = rng.random((count, 1)) < 0.5
    a = 2 * np.pi * turns * t + phase
    ramp = np.minimum(1.0, 4 * t)
    x = radius * ramp * np.cos(a) + tilt * length * t
    y = np.where(wave, 0.0, radius * ramp * np.sin(a))
    z = -length * t + 0.02 * t * t
    roots = rng.uniform(-0.05, 0.05, (count, 1, 3))
    return (np.stack([x, y, z], axis=-1) + roots).astype(np.float32)


@pytest.fixture(scope="module")
def hair():
    return synthetic_hair(3000, 1)


@pytest.fixture(scope="module")
def codec(hair):
    return perm.StrandCodec.fit(hair, num_coeffs=64)


# ---- codec ------------------------------------------------------------------------------------------

def test_strand_features_match_numpy_rfft(hair):
    rel = hair[:20, 1:] - hair[:20, :1]
    got = perm.hair.features(rel)
    assert got.shape == (20, 50, 6) and got.dtype == np.float32
    np.testing.assert_allclose(got, ref_features(hair[:20]), atol=2e-6)
    assert np.all(got[:, 0, 3:] == 0.0), "Im X_0 must be exactly zero"


def test_basis_shapes_and_orthonormality(codec):
    assert codec.num_coeffs == 64
    assert codec.mean_shape.shape == (1, 50, 6) and codec.mean_shape.dtype == np.float32
    B = codec.blend_shapes
    assert B.shape == (64, 50, 6) and B.dtype == np.float32
    G = B.reshape(64, -1).astype(np.float64) @ B.reshape(64, -1).astype(np.float64).T
    np.testing.assert_allclose(G, np.eye(64), atol=1e-5)
    v = codec.variance_ratio
    assert v.dtype == np.float64 and np.all(np.diff(v) <= 0) and v.sum() <= 1 + 1e-9


def test_fit_matches_numpy_pca(hair, codec):
    F = ref_features(hair).reshape(len(hair), -1)
    mean = F.mean(axis=0)
    np.testing.assert_allclose(codec.mean_shape.reshape(-1), mean, atol=1e-6)
    w, V = np.linalg.eigh(np.cov(F, rowvar=False))
    w, V = w[::-1], V[:, ::-1]
    np.testing.assert_allclose(codec.variance_ratio, w[:64] / w.sum(), rtol=1e-3, atol=1e-9)
    B = codec.blend_shapes.reshape(64, -1).astype(np.float64)
    # Components with a clear eigen-gap must agree up to sign.
    for k in range(8):
        if (w[k] - w[k + 1]) / w[0] > 1e-3:
            assert abs(abs(B[k] @ V[:, k]) - 1.0) < 1e-3, f"component {k} differs from numpy's eigenvector"


def test_encode_decode_match_reference(hair, codec):
    x = hair[:50]
    c = codec.encode(x)
    assert c.shape == (50, 64) and c.dtype == np.float32
    ref_c = ref_encode(x, codec.mean_shape, codec.blend_shapes)
    np.testing.assert_allclose(c, ref_c, atol=2e-6)
    roots = x[:, 0, :]
    s = codec.decode(c, roots)
    assert isinstance(s, perm.Strands) and s.num_strands == 50 and s.uniform_size == 100
    np.testing.assert_allclose(s.as_array(), ref_decode(c, roots, codec.mean_shape, codec.blend_shapes), atol=2e-6)
    rel = codec.decode_relative(c)
    assert rel.shape == (50, 100, 3)
    np.testing.assert_allclose(rel, ref_decode(c, np.zeros((50, 3)), codec.mean_shape, codec.blend_shapes),
                               atol=2e-6)
    # A perm.Strands works as well as an array.
    np.testing.assert_array_equal(codec.encode(perm.Strands.from_array(x)), c)


def test_encode_of_decode_is_identity(codec):
    rng = np.random.default_rng(5)
    c = rng.normal(0, 0.05, (64, 64)).astype(np.float32)
    roots = rng.normal(0, 0.1, (64, 3)).astype(np.float32)
    np.testing.assert_allclose(codec.encode(codec.decode(c, roots)), c, atol=1e-5)


def test_error_falls_monotonically_with_coefficient_count(codec):
    x = synthetic_hair(500, 77)  # held out
    c = codec.encode(x)
    errors = []
    for k in (1, 3, 5, 10, 15, 30, 64):
        r = codec.decode(np.ascontiguousarray(c[:, :k]), x[:, 0]).as_array()
        errors.append(ref_position_error(x, r))
        t = codec.truncate(k)
        assert t.num_coeffs == k
        np.testing.assert_allclose(t.decode(t.encode(x), x[:, 0]).as_array(), r, atol=1e-6)
    assert all(b < a for a, b in zip(errors, errors[1:])), errors
    assert errors[-1] < 1e-3, errors


def test_fit_is_deterministic_and_streaming_equals_one_shot(hair):
    a = perm.StrandCodec.fit(hair[:2500], num_coeffs=20)
    b = perm.StrandCodec.fit(hair[:2500], num_coeffs=20)
    chunks = [hair[0:3], hair[3:1100], perm.Strands.from_array(hair[1100:2048]), hair[2048:2500]]
    c = perm.StrandCodec.fit(iter(chunks), num_coeffs=20)
    for other in (b, c):
        np.testing.assert_array_equal(a.blend_shapes, other.blend_shapes)
        np.testing.assert_array_equal(a.mean_shape, other.mean_shape)
        np.testing.assert_array_equal(a.variance_ratio, other.variance_ratio)
    assert c.num_strands_fitted == 2500


def test_pca_recovers_known_low_rank_subspace():
    rng = np.random.default_rng(3)
    R = 4
    U = rng.normal(size=(300, R))
    U[3:6] = 0.0  # Im X_0 does not exist in real data
    U, _ = np.linalg.qr(U)
    mean = rng.normal(0, 0.01, 300)
    mean[3:6] = 0.0
    a = rng.normal(size=(3000, R)) * np.array([0.05, 0.03, 0.01, 0.005])
    F = (mean + a @ U.T).reshape(-1, 50, 6)
    rel = np.fft.irfft(F[..., :3] + 1j * F[..., 3:], n=99, axis=1, norm="ortho")
    roots = rng.normal(0, 0.1, (3000, 1, 3))
    pts = np.concatenate([np.zeros((3000, 1, 3)), rel], axis=1) + roots
    codec = perm.StrandCodec.fit(pts.astype(np.float32), num_coeffs=R)
    B = codec.blend_shapes.reshape(R, -1).astype(np.float64)
    assert np.linalg.norm(B.T @ B - U @ U.T) < 2e-3
    assert abs(codec.variance_ratio.sum() - 1.0) < 1e-4


def test_rejects_bad_input(codec):
    with pytest.raises(ValueError, match="resample"):
        codec.encode(np.zeros((3, 50, 3), np.float32))
    with pytest.raises(ValueError):
        codec.decode(np.zeros((3, 65), np.float32), np.zeros((3, 3), np.float32))
    with pytest.raises(ValueError):
        codec.decode(np.zeros((3, 64), np.float32), np.zeros((2, 3), np.float32))
    with pytest.raises(ValueError):
        codec.truncate(0)
    with pytest.raises(ValueError):
        perm.StrandCodec(np.zeros((1, 50, 6)), np.ones((2, 50, 6)))  # not orthonormal
    ragged = perm.Strands(np.random.default_rng(0).normal(size=(250, 3)).astype(np.float32),
                          np.array([0, 120, 250]))
    with pytest.raises(ValueError, match="resample"):
        perm.StrandCodec.fit(ragged)
    fitted = perm.StrandCodec.fit(ragged, num_coeffs=1, resample=True)
    assert fitted.num_strands_fitted == 2


def test_save_load_and_file_layout(codec, tmp_path):
    path = str(tmp_path / "codec.safetensors")
    codec.save(path)
    back = perm.StrandCodec.load(path)
    np.testing.assert_array_equal(back.blend_shapes, codec.blend_shapes)
    np.testing.assert_array_equal(back.variance_ratio, codec.variance_ratio)
    assert back.frame == "blender" and back.units == "m" and back.num_strands_fitted == 3000

    # Independent parse of the bytes: u64 LE header length, JSON header, raw little-endian data.
    raw = open(path, "rb").read()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    data = raw[8 + n:]
    meta = header.pop("__metadata__")
    assert meta["format"] == "perm-codec" and meta["version"] == "1" and meta["frame"] == "blender"
    assert meta["units"] == "m" and meta["num_strands_fitted"] == "3000"
    expect = {"mean_shape": ("F32", [1, 50, 6], "<f4"), "blend_shapes": ("F32", [64, 50, 6], "<f4"),
              "variance_ratio": ("F64", [64], "<f8")}
    assert set(header) == set(expect)
    for name, (dt, shape, np_dt) in expect.items():
        h = header[name]
        assert h["dtype"] == dt and h["shape"] == shape
        b, e = h["data_offsets"]
        arr = np.frombuffer(data[b:e], dtype=np_dt).reshape(shape)
        np.testing.assert_array_equal(arr, getattr(codec, name))


def test_load_rejects_bad_codecs(codec, tmp_path):
    good = str(tmp_path / "good.safetensors")
    codec.save(good)
    tensors, meta = perm.io.read_safetensors(good)
    bad = str(tmp_path / "bad.safetensors")

    t = dict(tensors)
    t["blend_shapes"] = t["blend_shapes"] * 1.01
    perm.io.write_safetensors(bad, t, meta)
    with pytest.raises(ValueError, match="orthonormal"):
        perm.StrandCodec.load(bad)
    t = dict(tensors)
    t["mean_shape"] = t["mean_shape"].reshape(50, 6)
    perm.io.write_safetensors(bad, t, meta)
    with pytest.raises(ValueError, match="mean_shape.*shape"):
        perm.StrandCodec.load(bad)
    t = dict(tensors)
    t["variance_ratio"] = t["variance_ratio"].astype(np.float32)
    perm.io.write_safetensors(bad, t, meta)
    with pytest.raises(ValueError, match="variance_ratio.*F32"):
        perm.StrandCodec.load(bad)
    perm.io.write_safetensors(bad, tensors, {"format": "other"})
    with pytest.raises(ValueError, match="bad.safetensors"):
        perm.StrandCodec.load(bad)


# ---- safetensors ------------------------------------------------------------------------------------

def test_safetensors_round_trip_dtypes(tmp_path):
    path = str(tmp_path / "t.safetensors")
    rng = np.random.default_rng(0)
    tensors = {
        "f32": rng.normal(size=(3, 4)).astype(np.float32),
        "f64": rng.normal(size=(5,)),
        "i32": np.arange(-3, 3, dtype=np.int32).reshape(2, 3),
        "i64": np.array([2**40, -1], dtype=np.int64),
        "u8": np.arange(7, dtype=np.uint8),
        "bool": np.array([[True, False], [False, True]]),
        "f16": np.array([1.5, -2.0], dtype=np.float16),
        "strided": np.arange(12, dtype=np.float32).reshape(3, 4)[:, ::2],
    }
    meta = {"config": json.dumps({"k": 64}), "licence": "MIT"}
    perm.io.write_safetensors(path, tensors, meta)
    got, got_meta = perm.io.read_safetensors(path)
    assert got_meta == meta
    assert set(got) == set(tensors)
    for k, v in tensors.items():
        assert got[k].dtype == v.dtype, k
        np.testing.assert_array_equal(got[k], v)
    # Independent check of the header written for each dtype.
    raw = open(path, "rb").read()
    (n,) = struct.unpack("<Q", raw[:8])
    assert (8 + n) % 8 == 0
    header = json.loads(raw[8:8 + n])
    names = {"f32": "F32", "f64": "F64", "i32": "I32", "i64": "I64", "u8": "U8", "bool": "BOOL", "f16": "F16"}
    for k, dt in names.items():
        assert header[k]["dtype"] == dt
        assert header[k]["shape"] == list(tensors[k].shape)
    assert header["__metadata__"] == meta
    with pytest.raises(TypeError):
        perm.io.write_safetensors(path, {"c": np.zeros(2, np.complex64)})
    with pytest.raises(TypeError):
        perm.io.write_safetensors(path, {"a": np.zeros(2)}, {"k": 3})
    # The failed writes above left the earlier file intact.
    assert set(perm.io.read_safetensors(path)[0]) == set(tensors)


def _file(tmp_path, header_obj, data=b"", length=None):
    h = header_obj if isinstance(header_obj, bytes) else json.dumps(header_obj).encode()
    p = tmp_path / "hostile.safetensors"
    p.write_bytes(struct.pack("<Q", len(h) if length is None else length) + h + data)
    return str(p)


@pytest.mark.parametrize("case, needle", [
    ("truncated", "too short"),
    ("header_too_long", "exceeds"),
    ("bad_json", "JSON"),
    ("overlap", "overlaps"),
    ("wrong_shape", "needs 12 bytes"),
    ("beyond", "beyond the data section"),
    ("unknown_dtype", "unknown dtype"),
])
def test_safetensors_hostile_files(tmp_path, case, needle):
    t4 = {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]}
    if case == "truncated":
        p = tmp_path / "hostile.safetensors"
        p.write_bytes(b"\x10\x00\x00")
        path = str(p)
    elif case == "header_too_long":
        path = _file(tmp_path, {"a": t4}, b"\0" * 4, length=10_000)
    elif case == "bad_json":
        path = _file(tmp_path, b'{"a": {"dtype": "F32",', b"\0" * 4)
    elif case == "overlap":
        path = _file(tmp_path, {"a": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]},
                                "b": {"dtype": "F32", "shape": [1], "data_offsets": [4, 8]}}, b"\0" * 8)
    elif case == "wrong_shape":
        path = _file(tmp_path, {"a": {"dtype": "F32", "shape": [3], "data_offsets": [0, 8]}}, b"\0" * 8)
    elif case == "beyond":
        path = _file(tmp_path, {"a": {"dtype": "F32", "shape": [4], "data_offsets": [0, 16]}}, b"\0" * 8)
    else:
        path = _file(tmp_path, {"a": dict(t4, dtype="Q7")}, b"\0" * 4)
    with pytest.raises(ValueError, match=needle) as e:
        perm.io.read_safetensors(path)
    assert "hostile.safetensors" in str(e.value)


# ---- CLI --------------------------------------------------------------------------------------------

def _write_data(path, strands):
    """USC/Perm .data (PERM_REFERENCE §3.1), written by hand."""
    with open(path, "wb") as f:
        f.write(struct.pack("<i", len(strands)))
        for s in strands:
            f.write(struct.pack("<i", len(s)))
            f.write(np.ascontiguousarray(s, dtype="<f4").tobytes())


@pytest.mark.skipif(not os.environ.get("PERM_CLI"), reason="PERM_CLI not set")
def test_cli_fit_eval_info(tmp_path):
    cli = os.environ["PERM_CLI"]
    a, b = str(tmp_path / "a.data"), str(tmp_path / "b.data")
    _write_data(a, synthetic_hair(600, 10))
    # Ragged point counts: the CLI must resample.
    _write_data(b, [s[::2] for s in synthetic_hair(400, 11)])
    out = str(tmp_path / "codec.safetensors")
    r = subprocess.run([cli, "codec", "fit", a, b, "--out", out, "--coeffs", "32"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    codec = perm.StrandCodec.load(out)
    assert codec.num_coeffs == 32 and codec.num_strands_fitted == 1000

    r = subprocess.run([cli, "codec", "eval", out, a, "--coeffs", "5,10,32"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rows = [line.split() for line in r.stdout.splitlines() if line.strip() and line.split()[0].isdigit()]
    assert [int(x[0]) for x in rows] == [5, 10, 32]
    pos = [float(x[1]) for x in rows]
    assert pos[0] > pos[1] > pos[2], r.stdout
    # Independent figure for k = 10: position error in mm of the numpy reference decode.
    x = ref_resample(synthetic_hair(600, 10))  # the CLI resamples every file
    c = ref_encode(x, codec.mean_shape, codec.blend_shapes)[:, :10]
    ref = ref_position_error(x, ref_decode(c, x[:, 0], codec.mean_shape, codec.blend_shapes)) * 1000
    assert abs(pos[1] - ref) < 1e-3 * max(ref, 1.0), (pos[1], ref)

    r = subprocess.run([cli, "codec", "info", out], capture_output=True, text=True)
    assert r.returncode == 0 and "32 coefficients" in r.stdout and "frame blender" in r.stdout, r.stdout

    r = subprocess.run([cli, "codec", "eval", out, a, "--coeffs", "5,99"], capture_output=True, text=True)
    assert r.returncode != 0 and "--coeffs" in r.stderr
    bad = str(tmp_path / "bad.safetensors")
    open(bad, "wb").write(b"\x08\0\0\0\0\0\0\0{}      ")
    r = subprocess.run([cli, "codec", "info", bad], capture_output=True, text=True)
    assert r.returncode != 0 and "bad.safetensors" in r.stderr
