"""perm io from Python: hair files, root sets, frames, and the `perm info` / `perm convert` CLI.

The .data checks are independent of perm's own writer: files are built with numpy/struct and perm's files
are decoded with numpy, following PERM_REFERENCE §3.1.
"""
import os
import struct
import subprocess

import numpy as np
import pytest

import perm

FORMATS = ["data", "hair", "ply", "obj"]


def ragged_strands(seed=0):
    rng = np.random.default_rng(seed)
    counts = [4, 1, 30, 2, 7]
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    points = (rng.standard_normal((offsets[-1], 3)) * 10.0 ** rng.integers(-3, 4, (offsets[-1], 1))).astype(np.float32)
    return perm.Strands(points, offsets), points, offsets


def assert_bit_equal(s, points, offsets):
    assert np.array_equal(s.offsets, offsets)
    assert s.points.dtype == np.float32
    assert np.array_equal(s.points.view(np.uint32), np.asarray(points, np.float32).view(np.uint32))


@pytest.mark.parametrize("fmt", FORMATS)
def test_every_format_round_trips_bit_exactly(tmp_path, fmt):
    s, points, offsets = ragged_strands(1)
    path = str(tmp_path / f"groom.{fmt}")
    perm.io.write_hair(path, s)
    assert_bit_equal(perm.io.read_hair(path), points, offsets)


def test_ascii_ply_and_obj_pairs_round_trip(tmp_path):
    s, points, offsets = ragged_strands(2)
    perm.io.write_hair(str(tmp_path / "a.ply"), s, ascii=True)
    assert open(tmp_path / "a.ply", "rb").read().startswith(b"ply\nformat ascii 1.0\n")
    assert_bit_equal(perm.io.read_hair(str(tmp_path / "a.ply")), points, offsets)
    perm.io.write_hair(str(tmp_path / "p.obj"), s, obj_pairs=True)
    lines = [l for l in open(tmp_path / "p.obj").read().splitlines() if l.startswith("l ")]
    # one pair per segment, plus the single line of the 1-point strand
    assert len(lines) == sum(max(n - 1, 1) for n in np.diff(offsets))
    assert_bit_equal(perm.io.read_hair(str(tmp_path / "p.obj")), points, offsets)


def test_formats_agree_with_each_other(tmp_path):
    s, _, _ = ragged_strands(3)
    read = []
    for fmt in FORMATS:
        perm.io.write_hair(str(tmp_path / f"g.{fmt}"), s)
        read.append(perm.io.read_hair(str(tmp_path / f"g.{fmt}")))
    for r in read[1:]:
        assert r == read[0]


def test_data_written_by_numpy_is_read_by_perm(tmp_path):
    rng = np.random.default_rng(4)
    strands = [rng.standard_normal((n, 3)).astype(np.float32) for n in (100, 0, 1, 57)]
    path = tmp_path / "np.data"
    with open(path, "wb") as f:
        f.write(struct.pack("<i", len(strands)))
        for a in strands:
            f.write(struct.pack("<i", len(a)))
            a.astype("<f4").tofile(f)
    s = perm.io.read_hair(str(path))
    assert s.num_strands == 4
    assert [int(n) for n in np.diff(s.offsets)] == [100, 0, 1, 57]
    assert np.array_equal(s.points, np.concatenate(strands))


def test_data_written_by_perm_is_read_by_numpy(tmp_path):
    arr = np.arange(2 * 100 * 3, dtype=np.float32).reshape(2, 100, 3) * np.float32(0.37)
    path = str(tmp_path / "perm.data")
    perm.io.write_hair(path, perm.Strands.from_array(arr))
    raw = open(path, "rb").read()
    assert struct.unpack_from("<i", raw, 0)[0] == 2
    pos = 4
    for c in range(2):
        assert struct.unpack_from("<i", raw, pos)[0] == 100
        got = np.frombuffer(raw, dtype="<f4", count=300, offset=pos + 4).reshape(100, 3)
        assert np.array_equal(got, arr[c])
        pos += 4 + 1200
    assert pos == len(raw)


def test_hair_attributes_round_trip(tmp_path):
    s, points, offsets = ragged_strands(5)
    a = perm.io.HairAttributes()
    a.thickness = np.linspace(0, 1, s.num_points, dtype=np.float32)
    a.colors = np.full((s.num_points, 3), 0.25, np.float32)
    a.default_transparency = 0.5
    a.default_color = (0.1, 0.2, 0.3)
    a.info = "pytest"
    path = str(tmp_path / "a.hair")
    perm.io.write_hair(path, s, attributes=a)
    r, b = perm.io.read_hair(path, attributes=True)
    assert_bit_equal(r, points, offsets)
    assert np.array_equal(b.thickness, a.thickness)
    assert np.array_equal(b.colors, a.colors)
    assert b.transparency.size == 0
    assert b.default_transparency == 0.5
    assert b.default_color == pytest.approx((0.1, 0.2, 0.3))
    assert b.info == "pytest"
    info = perm.io.read_hair_info(path)
    assert info["format"] == "hair" and info["strands"] == 5 and info["min_points"] == 1 and info["max_points"] == 30


@pytest.mark.parametrize(
    "fmt,data,needle",
    [
        ("data", struct.pack("<ii", 1, 4000000) + b"\0" * 12, "strand 0 claims 4000000 points"),
        ("data", struct.pack("<i", -5), "negative"),
        ("data", struct.pack("<i", 1 << 30), "num_strands claims"),
        ("hair", b"HAIX" + b"\0" * 124, "bad magic"),
        ("hair", b"HAIR" + struct.pack("<III", 1, 1 << 30, 2) + b"\0" * 112, "point_count"),
        ("ply", b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
                b"element strand 1\nproperty int vertex_count\nend_header\n0 nan 0\n1\n", "expected a finite float"),
        ("ply", b"ply\nformat ascii 2.0\n", "version"),
        ("obj", b"v 1 2\n", "line 1: vertex 1 coordinate z"),
        ("obj", b"v 1 2 3\nl 1 9\n", "line 2: line index 9 is out of range"),
    ],
)
def test_hostile_bytes_give_errors_naming_the_field(fmt, data, needle):
    with pytest.raises(RuntimeError, match=needle) as e:
        perm.io.parse_hair(data, fmt, name="evil." + fmt)
    assert "evil." + fmt in str(e.value)


def test_truncated_files_fail_cleanly(tmp_path):
    s, _, _ = ragged_strands(6)
    for fmt in FORMATS:
        full = perm.io.encode_hair(s, fmt)
        for cut in (0, 1, 7, len(full) // 2, len(full) - 1):
            try:
                r = perm.io.parse_hair(full[:cut], fmt, name="cut")
            except RuntimeError as e:
                assert "cut" in str(e)
            else:  # text formats cut at a line end are valid, shorter files
                assert fmt in ("obj", "ply") and r.num_points <= s.num_points


def test_roots_round_trip_and_normalise(tmp_path):
    path = tmp_path / "roots.txt"
    path.write_text("2\n1.5 2 3\n0 6.283185 0\n-1 0 4\n0 0 -2\n")
    pos, nrm = perm.io.read_roots(str(path))
    assert pos.shape == (2, 3) and nrm.dtype == np.float32
    assert np.allclose(nrm, [[0, 1, 0], [0, 0, -1]])
    out = str(tmp_path / "out.txt")
    perm.io.write_roots(out, pos, nrm)
    p2, n2 = perm.io.read_roots(out)
    assert np.array_equal(p2, pos) and np.array_equal(n2, nrm)
    # A zero or NaN normal no longer refuses the file: it is (0, 0, 0) and listed.
    path.write_text("2\n0 0 0\n0 0 0\n1 1 1\nnan 0 1\n")
    pos, nrm, bad = perm.io.read_roots(str(path), bad_normals=True)
    assert bad.tolist() == [0, 1] and not nrm.any()
    path.write_text("5\n0 0 0\n0 0 1\n")
    with pytest.raises(RuntimeError, match="root count N = 5"):
        perm.io.read_roots(str(path))


def test_frames_map_known_axes_and_round_trip():
    # official Perm: +Y up in cm -> ours: +Z up in m; Perm's face direction +Z -> ours -Y
    got = perm.io.convert_frame(np.array([[0, 100, 0], [0, 0, 100], [100, 0, 0]], np.float32), "perm", "blender")
    assert np.array_equal(got, np.array([[0, 0, 1], [0, -1, 0], [1, 0, 0]], np.float32))
    R, scale = perm.io.frame_transform("usc", "blender")
    assert scale == 1.0 and np.isclose(np.linalg.det(R), 1.0)
    assert np.array_equal(perm.io.convert_frame(np.array([0, 1, 0], np.float32), "usc", "perm"), [0, 100, 0])
    n = perm.io.convert_frame(np.array([[0, 1, 0]], np.float32), "perm", "blender", directions=True)
    assert np.array_equal(n, [[0, 0, 1]])
    s, points, _ = ragged_strands(7)
    moved = perm.io.convert_frame(s, "blender", "perm")
    assert np.array_equal(s.points, points), "the input must not change"
    back = perm.io.convert_frame(moved, "perm", "blender")
    assert np.allclose(back.points, points, rtol=1e-6, atol=0)
    with pytest.raises(ValueError, match="unknown frame"):
        perm.io.convert_frame(s, "maya", "blender")


CLI = os.environ.get("PERM_CLI")


@pytest.mark.skipif(not CLI or not os.path.exists(CLI), reason="PERM_CLI not set")
def test_cli_info_and_convert(tmp_path):
    arr = np.zeros((3, 10, 3), np.float32)
    arr[:, :, 1] = np.arange(10) * 2.0  # 18 cm tall strands, +Y up (perm frame)
    src = str(tmp_path / "in.data")
    perm.io.write_hair(src, perm.Strands.from_array(arr))
    out = subprocess.run([CLI, "info", src], capture_output=True, text=True, check=True).stdout
    assert "3 strands, 30 points" in out
    dst = str(tmp_path / "out.ply")
    out = subprocess.run([CLI, "convert", src, dst, "--resample", "5", "--from-frame", "perm", "--to-frame",
                          "blender"], capture_output=True, text=True, check=True).stdout
    assert "frame perm -> blender" in out and "wrote" in out
    r = perm.io.read_hair(dst)
    assert r.uniform_size == 5
    assert np.allclose(r.as_array()[0, -1], [0, 0, 0.18], atol=1e-6)
    bad = subprocess.run([CLI, "convert", src, str(tmp_path / "x.xyz")], capture_output=True, text=True)
    assert bad.returncode != 0 and "unknown hair file extension" in bad.stderr
    roots = tmp_path / "r.txt"
    roots.write_text("1\n0 10 0\n0 1 0\n")
    out = subprocess.run([CLI, "info", str(roots)], capture_output=True, text=True, check=True).stdout
    assert "1 roots" in out


# ---- the formats other tools write (issue 31): files made here with numpy / struct / zipfile ------------------


def test_npy_and_npz_written_by_numpy_are_read_bit_exactly(tmp_path):
    rng = np.random.default_rng(8)
    a = rng.standard_normal((6, 9, 3)).astype(np.float32)
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "a64.npy", a.astype(np.float64))
    np.save(tmp_path / "be.npy", a.astype(">f4"))
    np.savez(tmp_path / "a.npz", strands=a, other=np.zeros(4))
    np.savez_compressed(tmp_path / "c.npz", hair=a, roots=np.zeros((6, 3), np.float32))
    for name in ("a.npy", "a64.npy", "be.npy", "a.npz", "c.npz"):
        s = perm.io.read_hair(str(tmp_path / name))
        assert_bit_equal(s, a.reshape(-1, 3), np.arange(7) * 9)
    s, info = perm.io.read_hair(str(tmp_path / "c.npz"), info=True)
    assert "hair.npy (deflated)" in info["dialect"]
    np.save(tmp_path / "flat.npy", a.reshape(-1, 3))
    with pytest.raises(RuntimeError, match="points-per-strand"):
        perm.io.read_hair(str(tmp_path / "flat.npy"))
    assert perm.io.read_hair(str(tmp_path / "flat.npy"), points_per_strand=9) == perm.io.read_hair(str(tmp_path / "a.npy"))


def test_npy_and_npz_written_by_perm_are_read_by_numpy(tmp_path):
    a = (np.arange(4 * 5 * 3, dtype=np.float32).reshape(4, 5, 3) * np.float32(0.37))
    s = perm.Strands.from_array(a)
    perm.io.write_hair(str(tmp_path / "p.npy"), s)
    perm.io.write_hair(str(tmp_path / "p.npz"), s)
    got = np.load(tmp_path / "p.npy")
    assert got.dtype == np.dtype("<f4") and np.array_equal(got, a)
    with np.load(tmp_path / "p.npz") as z:
        assert list(z.keys()) == ["strands"] and np.array_equal(z["strands"], a)
    ragged, _, _ = ragged_strands(1)
    with pytest.raises(ValueError, match="same P for every strand"):
        perm.io.write_hair(str(tmp_path / "r.npy"), ragged)


def test_ct2hair_bin_and_hairutil_ply_built_with_struct(tmp_path):
    rng = np.random.default_rng(9)
    strands = [rng.standard_normal((n, 3)).astype(np.float32) for n in (5, 2, 12)]
    with open(tmp_path / "c.bin", "wb") as f:
        f.write(struct.pack("<i", len(strands)))
        for p in strands:
            f.write(struct.pack("<i", len(p)))
            f.write(np.concatenate([p, np.full((len(p), 4), 7, np.float32)], 1).astype("<f4").tobytes())
    pts = np.concatenate(strands)
    offsets = np.array([0, 5, 7, 19])
    assert_bit_equal(perm.io.read_hair(str(tmp_path / "c.bin")), pts, offsets)
    # hairutil / CT2Hair PLY: x y z red green blue, a strand element of ushort nsegs, an edge element.
    edges = [(i, i + 1) for s, e in zip(offsets[:-1], offsets[1:]) for i in range(s, e - 1)]
    head = ("ply\nformat binary_big_endian 1.0\nelement vertex %d\nproperty float x\nproperty float y\n"
            "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement strand 3\n"
            "property ushort nsegs\nelement edge %d\nproperty int vertex1\nproperty int vertex2\nend_header\n"
            % (len(pts), len(edges))).encode()
    body = b"".join(struct.pack(">3f3B", *p, 9, 9, 9) for p in pts.tolist())
    body += struct.pack(">3H", 4, 1, 11) + b"".join(struct.pack(">2i", *e) for e in edges)
    (tmp_path / "hu.ply").write_bytes(head + body)
    s, info = perm.io.read_hair(str(tmp_path / "hu.ply"), info=True)
    assert_bit_equal(s, pts, offsets)
    assert "nsegs" in info["dialect"] and "binary_big_endian" in info["dialect"]
    # The same without the strand element: the edges say where strands start.
    no_strands = head.replace(b"element strand 3\nproperty ushort nsegs\n", b"")
    body = b"".join(struct.pack(">3f3B", *p, 9, 9, 9) for p in pts.tolist()) + b"".join(
        struct.pack(">2i", *e) for e in reversed(edges))
    (tmp_path / "e.ply").write_bytes(no_strands + body)
    assert_bit_equal(perm.io.read_hair(str(tmp_path / "e.ply")), pts, offsets)
    # Vertices only: points_per_strand.
    v = ("ply\nformat ascii 1.0\nelement vertex 6\nproperty float x\nproperty float y\nproperty float z\n"
         "end_header\n" + "".join("%d 0 0\n" % i for i in range(6)))
    assert [int(n) for n in np.diff(perm.io.parse_hair(v.encode(), "ply", points_per_strand=3).offsets)] == [3, 3]


def test_usda_units_up_axis_and_widths(tmp_path):
    text = """#usda 1.0
(
    metersPerUnit = 0.01
    upAxis = "Y"
)

def Xform "groom"
{
    def BasisCurves "hair"
    {
        uniform token type = "cubic"
        uniform token basis = "bspline"
        int[] curveVertexCounts = [3]
        point3f[] points = [(0, 10, 0), (0, 12, 1), (0, 14, 2)]
        float[] widths = [0.1, 0.1, 0.05] (
            interpolation = "vertex"
        )
    }
}
"""
    (tmp_path / "h.usda").write_text(text)
    s, a, info = perm.io.read_hair(str(tmp_path / "h.usda"), attributes=True, info=True)
    assert info["meters_per_unit"] == 0.01 and info["meters_per_unit_authored"] and info["up_axis"] == "Y"
    # cm, Y up -> m, Z up: (x, y, z) -> (x, -z, y) / 100
    assert np.allclose(s.points, [[0, 0, 0.10], [0, -0.01, 0.12], [0, -0.02, 0.14]], atol=0, rtol=1e-6)
    assert np.allclose(a.thickness, [0.001, 0.001, 0.0005], rtol=1e-6)
    d = perm.io.read_hair_info(str(tmp_path / "h.usda"))
    assert d["format"] == "usda" and d["up_axis"] == "Y" and d["strands"] == 1
    # What we write we read back, bit-exactly, widths included.
    perm.io.write_hair(str(tmp_path / "w.usda"), s, attributes=a)
    w = (tmp_path / "w.usda").read_text()
    assert "metersPerUnit = 1" in w and 'upAxis = "Z"' in w
    s2, a2 = perm.io.read_hair(str(tmp_path / "w.usda"), attributes=True)
    assert s2 == s and np.array_equal(a2.thickness, a.thickness)
    (tmp_path / "b.usd").write_bytes(b"PXR-USDC" + bytes(64))
    with pytest.raises(RuntimeError, match="only text USD is read"):
        perm.io.read_hair(str(tmp_path / "b.usd"))


@pytest.mark.skipif(not CLI or not os.path.exists(CLI), reason="PERM_CLI not set")
def test_cli_says_what_it_assumed(tmp_path):
    ply = tmp_path / "v.ply"
    ply.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
                   "end_header\n0 0 0\n0 0 10\n5 0 0\n5 0 10\n")
    bad = subprocess.run([CLI, "info", str(ply)], capture_output=True, text=True)
    assert bad.returncode != 0 and "--points-per-strand" in bad.stderr
    out = subprocess.run([CLI, "info", str(ply), "--points-per-strand", "2", "--units", "mm"], capture_output=True,
                         text=True, check=True).stdout
    assert "read as: ascii, vertices only, 2 points per strand" in out
    assert "units: mm (--units), scaled to metres" in out and "up axis: as in the file" in out
    dst = tmp_path / "v.usda"
    subprocess.run([CLI, "convert", str(ply), str(dst), "--points-per-strand", "2", "--units", "mm"], check=True,
                   capture_output=True)
    s = perm.io.read_hair(str(dst))
    assert np.array_equal(s.points[1], np.float32([0, 0, 0.01]))
    out = subprocess.run([CLI, "info", str(dst)], capture_output=True, text=True, check=True).stdout
    assert "metersPerUnit = 1 (authored)" in out and "up axis: Z (authored)" in out
    roots = tmp_path / "r.txt"
    roots.write_text("2\n0 0 0\n0 0 1\n1 1 1\n0 0 0\n")
    r = subprocess.run([CLI, "info", str(roots)], capture_output=True, text=True, check=True)
    assert "root 1 (line 5): normal is zero or not finite" in r.stderr
    assert "1 roots with a zero or non-finite normal" in r.stdout
