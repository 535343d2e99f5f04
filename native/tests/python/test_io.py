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
    perm.write_hair(path, s)
    assert_bit_equal(perm.read_hair(path), points, offsets)


def test_ascii_ply_and_obj_pairs_round_trip(tmp_path):
    s, points, offsets = ragged_strands(2)
    perm.write_hair(str(tmp_path / "a.ply"), s, ascii=True)
    assert open(tmp_path / "a.ply", "rb").read().startswith(b"ply\nformat ascii 1.0\n")
    assert_bit_equal(perm.read_hair(str(tmp_path / "a.ply")), points, offsets)
    perm.write_hair(str(tmp_path / "p.obj"), s, obj_pairs=True)
    lines = [l for l in open(tmp_path / "p.obj").read().splitlines() if l.startswith("l ")]
    # one pair per segment, plus the single line of the 1-point strand
    assert len(lines) == sum(max(n - 1, 1) for n in np.diff(offsets))
    assert_bit_equal(perm.read_hair(str(tmp_path / "p.obj")), points, offsets)


def test_formats_agree_with_each_other(tmp_path):
    s, _, _ = ragged_strands(3)
    read = []
    for fmt in FORMATS:
        perm.write_hair(str(tmp_path / f"g.{fmt}"), s)
        read.append(perm.read_hair(str(tmp_path / f"g.{fmt}")))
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
    s = perm.read_hair(str(path))
    assert s.num_strands == 4
    assert [int(n) for n in np.diff(s.offsets)] == [100, 0, 1, 57]
    assert np.array_equal(s.points, np.concatenate(strands))


def test_data_written_by_perm_is_read_by_numpy(tmp_path):
    arr = np.arange(2 * 100 * 3, dtype=np.float32).reshape(2, 100, 3) * np.float32(0.37)
    path = str(tmp_path / "perm.data")
    perm.write_hair(path, perm.Strands.from_array(arr))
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
    a = perm.HairAttributes()
    a.thickness = np.linspace(0, 1, s.num_points, dtype=np.float32)
    a.colors = np.full((s.num_points, 3), 0.25, np.float32)
    a.default_transparency = 0.5
    a.default_color = (0.1, 0.2, 0.3)
    a.info = "pytest"
    path = str(tmp_path / "a.hair")
    perm.write_hair(path, s, attributes=a)
    r, b = perm.read_hair(path, attributes=True)
    assert_bit_equal(r, points, offsets)
    assert np.array_equal(b.thickness, a.thickness)
    assert np.array_equal(b.colors, a.colors)
    assert b.transparency.size == 0
    assert b.default_transparency == 0.5
    assert b.default_color == pytest.approx((0.1, 0.2, 0.3))
    assert b.info == "pytest"
    info = perm.read_hair_info(path)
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
        perm.parse_hair(data, fmt, name="evil." + fmt)
    assert "evil." + fmt in str(e.value)


def test_truncated_files_fail_cleanly(tmp_path):
    s, _, _ = ragged_strands(6)
    for fmt in FORMATS:
        full = perm.encode_hair(s, fmt)
        for cut in (0, 1, 7, len(full) // 2, len(full) - 1):
            try:
                r = perm.parse_hair(full[:cut], fmt, name="cut")
            except RuntimeError as e:
                assert "cut" in str(e)
            else:  # text formats cut at a line end are valid, shorter files
                assert fmt in ("obj", "ply") and r.num_points <= s.num_points


def test_roots_round_trip_and_normalise(tmp_path):
    path = tmp_path / "roots.txt"
    path.write_text("2\n1.5 2 3\n0 6.283185 0\n-1 0 4\n0 0 -2\n")
    pos, nrm = perm.read_roots(str(path))
    assert pos.shape == (2, 3) and nrm.dtype == np.float32
    assert np.allclose(nrm, [[0, 1, 0], [0, 0, -1]])
    out = str(tmp_path / "out.txt")
    perm.write_roots(out, pos, nrm)
    p2, n2 = perm.read_roots(out)
    assert np.array_equal(p2, pos) and np.array_equal(n2, nrm)
    path.write_text("1\n0 0 0\n0 0 0\n")
    with pytest.raises(RuntimeError, match="root 0 normal is zero"):
        perm.read_roots(str(path))
    path.write_text("5\n0 0 0\n0 0 1\n")
    with pytest.raises(RuntimeError, match="root count N = 5"):
        perm.read_roots(str(path))


def test_frames_map_known_axes_and_round_trip():
    # official Perm: +Y up in cm -> ours: +Z up in m; Perm's face direction +Z -> ours -Y
    got = perm.convert_frame(np.array([[0, 100, 0], [0, 0, 100], [100, 0, 0]], np.float32), "perm", "blender")
    assert np.array_equal(got, np.array([[0, 0, 1], [0, -1, 0], [1, 0, 0]], np.float32))
    R, scale = perm.frame_transform("usc", "blender")
    assert scale == 1.0 and np.isclose(np.linalg.det(R), 1.0)
    assert np.array_equal(perm.convert_frame(np.array([0, 1, 0], np.float32), "usc", "perm"), [0, 100, 0])
    n = perm.convert_frame(np.array([[0, 1, 0]], np.float32), "perm", "blender", directions=True)
    assert np.array_equal(n, [[0, 0, 1]])
    s, points, _ = ragged_strands(7)
    moved = perm.convert_frame(s, "blender", "perm")
    assert np.array_equal(s.points, points), "the input must not change"
    back = perm.convert_frame(moved, "perm", "blender")
    assert np.allclose(back.points, points, rtol=1e-6, atol=0)
    with pytest.raises(ValueError, match="unknown frame"):
        perm.convert_frame(s, "maya", "blender")


CLI = os.environ.get("PERM_CLI")


@pytest.mark.skipif(not CLI or not os.path.exists(CLI), reason="PERM_CLI not set")
def test_cli_info_and_convert(tmp_path):
    arr = np.zeros((3, 10, 3), np.float32)
    arr[:, :, 1] = np.arange(10) * 2.0  # 18 cm tall strands, +Y up (perm frame)
    src = str(tmp_path / "in.data")
    perm.write_hair(src, perm.Strands.from_array(arr))
    out = subprocess.run([CLI, "info", src], capture_output=True, text=True, check=True).stdout
    assert "3 strands, 30 points" in out
    dst = str(tmp_path / "out.ply")
    out = subprocess.run([CLI, "convert", src, dst, "--resample", "5", "--from-frame", "perm", "--to-frame",
                          "blender"], capture_output=True, text=True, check=True).stdout
    assert "frame perm -> blender" in out and "wrote" in out
    r = perm.read_hair(dst)
    assert r.uniform_size == 5
    assert np.allclose(r.as_array()[0, -1], [0, 0, 0.18], atol=1e-6)
    bad = subprocess.run([CLI, "convert", src, str(tmp_path / "x.xyz")], capture_output=True, text=True)
    assert bad.returncode != 0 and "unknown hair file extension" in bad.stderr
    roots = tmp_path / "r.txt"
    roots.write_text("1\n0 10 0\n0 1 0\n")
    out = subprocess.run([CLI, "info", str(roots)], capture_output=True, text=True, check=True).stdout
    assert "1 roots" in out
