"""Regenerate the seed corpora in corpus/<target>/ (small valid and broken files).

Run with the built module on the path:  PYTHONPATH=<build>/python /usr/bin/python3 native/fuzz/make_corpus.py
Seeds for mesh_obj and png are hand-written / built with zlib, independent of perm.
"""
import json
import os
import struct
import zlib

import numpy as np

import perm

HERE = os.path.dirname(os.path.abspath(__file__))


def put(target, name, data):
    d = os.path.join(HERE, "corpus", target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, name), "wb") as f:
        f.write(data if isinstance(data, bytes) else data.encode())


def groom():
    rng = np.random.default_rng(0)
    counts = [3, 1, 5, 2]
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return perm.Strands(rng.standard_normal((offsets[-1], 3)).astype(np.float32), offsets)


def main():
    s = groom()
    u = perm.Strands.from_array(np.linspace(0, 1, 2 * 4 * 3, dtype=np.float32).reshape(2, 4, 3))
    for fmt in ("data", "hair", "ply", "obj"):
        good = perm.io.encode_hair(s, fmt)
        put(fmt, "ragged." + fmt, good)
        put(fmt, "uniform." + fmt, perm.io.encode_hair(u, fmt))
        put(fmt, "empty." + fmt, perm.io.encode_hair(perm.Strands(), fmt))
        put(fmt, "truncated." + fmt, good[: len(good) * 2 // 3])
    put("ply", "ragged_ascii.ply", perm.io.encode_hair(s, "ply", ascii=True))
    put("obj", "pairs.obj", perm.io.encode_hair(s, "obj", obj_pairs=True))
    a = perm.io.HairAttributes()
    a.thickness = np.ones(s.num_points, np.float32)
    a.colors = np.zeros((s.num_points, 3), np.float32)
    a.transparency = np.zeros(s.num_points, np.float32)
    put("hair", "attributes.hair", perm.io.encode_hair(s, "hair", attributes=a))
    put("data", "huge_count.data", struct.pack("<iii", 2, 0x7FFFFFF0, 0))
    put("data", "negative.data", struct.pack("<ii", 1, -4))
    put("hair", "huge_count.hair", b"HAIR" + struct.pack("<IIII", 0xFFFFFFFF, 0xFFFFFFFF, 0x1F, 1) + b"\0" * 112)
    put("ply", "variants.ply",
        "ply\nformat ascii 1.0\ncomment c\nelement vertex 4\nproperty double x\nproperty double y\n"
        "property double z\nproperty int strand_id\nelement face 0\nproperty list uchar int vertex_indices\n"
        "end_header\n0 0 0 1\n1 0 0 1\n0 1 0 2\n0 2 0 2\n")
    put("ply", "lists.ply",
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        "element curve 2\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 1 1\n2 2 2\n2 0 1\n1 2\n")
    put("ply", "segments_be.ply",
        b"ply\nformat binary_big_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
        b"property float z\nelement strand 1\nproperty ushort segments\nend_header\n"
        + struct.pack(">6f", 0, 0, 0, 1, 2, 3) + struct.pack(">H", 1))
    # The formats other tools write (issue 31).
    for fmt in ("bin", "npy", "npz", "usda"):
        src = u if fmt in ("npy", "npz") else s
        if fmt == "usda":
            src = perm.Strands(np.arange(15, dtype=np.float32).reshape(5, 3) * np.float32(0.1), np.array([0, 2, 5]))
        good = perm.io.encode_hair(src, fmt)
        put(fmt, "good." + fmt, good)
        put(fmt, "empty." + fmt, perm.io.encode_hair(perm.Strands(), fmt))
        put(fmt, "truncated." + fmt, good[: len(good) * 2 // 3])
    put("bin", "huge_count.bin", struct.pack("<iii", 1, 0x7FFFFFF0, 0))
    arr = np.linspace(-1, 1, 2 * 3 * 3).reshape(2, 3, 3)
    def npy(descr, shape, data, version=1):
        h = "{'descr': '%s', 'fortran_order': False, 'shape': %s, }" % (descr, shape)
        pre = 10 if version == 1 else 12
        h += " " * ((64 - (pre + len(h) + 1) % 64) % 64) + "\n"
        size = struct.pack("<H", len(h)) if version == 1 else struct.pack("<I", len(h))
        return b"\x93NUMPY" + bytes([version, 0]) + size + h.encode() + data
    put("npy", "f8_v2.npy", npy("<f8", "(2, 3, 3)", arr.astype("<f8").tobytes(), 2))
    put("npy", "be_v3.npy", npy(">f4", "(2, 3, 3)", arr.astype(">f4").tobytes(), 3))
    put("npy", "huge_shape.npy", npy("<f4", "(100000, 100000, 3)", b"\0" * 16))
    import io
    import zipfile
    for name, comp in (("stored.npz", zipfile.ZIP_STORED), ("deflated.npz", zipfile.ZIP_DEFLATED)):
        b = io.BytesIO()
        with zipfile.ZipFile(b, "w", comp) as z:
            z.writestr("hair.npy", npy("<f4", "(2, 3, 3)", arr.astype("<f4").tobytes()))
            z.writestr("roots.npy", npy("<f4", "(2, 3)", arr[:, 0].astype("<f4").tobytes()))
        put("npz", name, b.getvalue())
    put("usda", "blender.usda",
        '#usda 1.0\n(\n    doc = "Blender v4.2.0"\n    metersPerUnit = 1\n    upAxis = "Z"\n)\n\n'
        'def Xform "root"\n{\n    def BasisCurves "Curves" (\n        prepend apiSchemas = ["MaterialBindingAPI"]\n'
        '    )\n    {\n        uniform token basis = "catmullRom"\n        int[] curveVertexCounts = [3, 2]\n'
        '        point3f[] points = [(0, 0, 0), (0, 0, 0.1), (0, 0.05, 0.2), (1, 1, 1), (1.5, 1, 1)]\n'
        '        uniform token type = "cubic"\n        float[] widths = [0.001, 0.001, 0.0005, 0.002, 0.001] (\n'
        '            interpolation = "vertex"\n        )\n        uniform token wrap = "pinned"\n'
        '        rel material:binding = </root/_materials/Hair>\n    }\n}\n')
    put("usda", "yup_samples.usda",
        '#usda 1.0\ndef BasisCurves "c"\n{\n    uniform token type = "cubic"\n    uniform token basis = "bezier"\n'
        '    int[] curveVertexCounts = [4]\n    point3d[] points.timeSamples = {\n'
        '        2: [(0, 0, 0), (1, 1, 1), (2, 2, 2), (3, 3, 3)],\n        1: None,\n    }\n}\n')
    put("usda", "crate.usdc", b"PXR-USDC" + b"\0" * 80)
    put("ply", "hairutil.ply",
        b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        b"property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement strand 1\n"
        b"property ushort nsegs\nelement edge 2\nproperty int vertex1\nproperty int vertex2\nend_header\n"
        + b"".join(struct.pack("<3f3B", i, 0, 0, 1, 2, 3) for i in range(3)) + struct.pack("<H", 2)
        + struct.pack("<4i", 0, 1, 1, 2))
    put("ply", "edges_ascii.ply",
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        "element edge 2\nproperty int vertex1\nproperty int vertex2\nend_header\n0 0 0\n1 0 0\n2 0 0\n3 0 0\n"
        "2 3\n0 1\n")
    put("obj", "negative.obj", "v 0 0 0\nv 1 0 0\nl -2 -1\nv 2 2 2\nv 3 3 3\nv 4 4 4\nl -3 -2 -1\nl 6\n")
    put("obj", "loop.obj", "v 0 0 0\nv 1 0 0\nv 1 1 0\nl 1 2 3 1\n")
    put("obj", "branch.obj", "v 0 0 0\nv 1 0 0\nv 1 1 0\nl 1 2\nl 1 3\n")
    put("roots", "two.txt", "2\n0.5 17.25 3\n0 6.283185 0\n-1 16 -3\n0.1 0.9 0.2\n")
    put("roots", "zero_normal.txt", "1\n0 0 0\n0 0 0\n")
    put("roots", "huge.txt", "2000000000\n0 0 0\n0 0 1\n")
    put("roots", "nan.txt", "1\nnan 0 0\n0 0 1\n")
    put("mesh_obj", "tri.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nf 1/1 2/2 3/3\n")
    put("mesh_obj", "quad_neg.obj", "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf -4 -3 -2 -1\n")
    put("mesh_obj", "bad_index.obj", "v 0 0 0\nf 1 2 3\n")

    def png(w, h, color_type, channels, rows):
        def chunk(t, d):
            return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)
        raw = b"".join(b"\0" + bytes(r) for r in rows)
        return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, color_type, 0, 0, 0))
                + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))
    put("png", "grey2x2.png", png(2, 2, 0, 1, [[0, 255], [255, 0]]))
    put("png", "rgba1x1.png", png(1, 1, 6, 4, [[1, 2, 3, 4]]))
    good = png(3, 1, 2, 3, [[9] * 9])
    put("png", "truncated.png", good[:30])
    put("png", "huge_dims.png", png(0x7FFFFFFF, 0x7FFFFFFF, 0, 1, [[0]]))
    # At the reader's limits: 32768 px a side (libpng's user limit), 40 Mpx in all (refused before decoding).
    put("png", "side_past_limit.png", png(32769, 1, 0, 1, [[0] * 32769]))
    put("png", "pixels_past_limit.png", png(8000, 6000, 0, 1, [[0]]))
    put("png", "pixels_at_limit.png", png(8000, 5000, 0, 1, [[0]]))  # accepted size, truncated image data

    # Model files: a random-weight `tiny` model (needs assets/head; PERM_ASSETS_DIR or the repository layout).
    d = os.path.join(HERE, "corpus", "model")
    os.makedirs(d, exist_ok=True)
    path = os.path.join(d, "tiny.safetensors")
    # A micro configuration (~10k parameters) keeps libFuzzer's executions fast.
    import json
    cfg = json.loads(perm.Model.random("tiny", seed=1).native.config_json)
    cfg["name"] = "custom"
    for net, res in (("guide", 4), ("residual", 16)):
        cfg[net].update(z_dim=8, w_dim=8, img_resolution=res, channel_base=16, channel_max=4, decoder_hidden=4)
    cfg["superres"].update(guide_resolution=4, resolution=16, base_channels=1)
    cfg["encoder"].update(embed_channels=2, channels=[4], w_dim=8, se_reduction=2)
    perm.Model.random(json.dumps(cfg), seed=1).save(path, {"licence": "generated test data"})
    with open(path, "rb") as f:
        data = f.read()
    put("model", "tiny_cut.safetensors", data[: len(data) // 2])
    size_limit_seeds(data)


def safetensors(header, data=b"", header_len=None):
    """A safetensors file from a header dict (or raw header bytes) and its data section."""
    h = header if isinstance(header, bytes) else json.dumps(header, separators=(",", ":")).encode()
    return struct.pack("<Q", len(h) if header_len is None else header_len) + h + data


def zip_with_sizes(members, method, claim=None):
    """A zip of (name, bytes) members; claim: an uncompressed size written into every header instead of the
    real one (a declared size the data cannot back)."""
    import io
    import zipfile
    b = io.BytesIO()
    with zipfile.ZipFile(b, "w", method) as z:
        for name, body in members:  # a fixed date: the same bytes on every run
            z.writestr(zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0)), body, compress_type=method)
    out = bytearray(b.getvalue())
    if claim is not None:
        for sig, field in ((b"PK\x03\x04", 22), (b"PK\x01\x02", 24)):  # local / central uncompressed size
            at = out.find(sig)
            while at >= 0:
                out[at + field:at + field + 4] = struct.pack("<I", claim)
                at = out.find(sig, at + 4)
    return bytes(out)


def size_limit_seeds(model_bytes):
    """Inputs at and past the size limits the readers enforce (issue 30): each declares far more than it holds,
    or sits at the boundary of a limit, so the fuzzers start next to the checks instead of finding them."""
    import zipfile
    f32 = struct.pack("<4f", 1, 2, 3, 4)
    # safetensors: aliased and overlapping ranges (copied only after the tiling check), holes, huge shapes
    # and offsets, a header length past the limit.
    t = lambda b, e, shape, dtype="F32": {"dtype": dtype, "shape": shape, "data_offsets": [b, e]}  # noqa: E731
    put("safetensors", "aliased.safetensors", safetensors({"a": t(0, 16, [4]), "b": t(0, 16, [2, 2])}, f32))
    put("safetensors", "many_aliases.safetensors",
        safetensors({"t%03d" % i: t(0, 1024, [256]) for i in range(64)}, b"\0" * 1024))
    put("safetensors", "overlap.safetensors", safetensors({"a": t(0, 12, [3]), "b": t(4, 16, [3])}, f32))
    put("safetensors", "hole.safetensors", safetensors({"a": t(0, 4, [1]), "b": t(8, 16, [2])}, f32))
    put("safetensors", "huge_shape.safetensors", safetensors({"a": t(0, 16, [1 << 62, 4])}, f32))
    put("safetensors", "shape_overflow.safetensors", safetensors({"a": t(0, 16, [1 << 32, 1 << 32, 1 << 32])}, f32))
    put("safetensors", "huge_offsets.safetensors", safetensors({"a": t(0, (1 << 63) + 16, [4])}, f32))
    put("safetensors", "huge_header_len.safetensors", safetensors({"a": t(0, 16, [4])}, f32, header_len=1 << 62))
    put("safetensors", "negative_shape.safetensors", safetensors({"a": t(0, 16, [-4])}, f32))
    put("safetensors", "metadata.safetensors",
        safetensors({"__metadata__": {"k": "v" * 64}, "x": t(0, 16, [2, 2]), "i": t(16, 24, [1], "I64")},
                    f32 + struct.pack("<q", -1)))
    # model files: configurations that ask for more than any file can hold, checked before anything is built.
    # Metadata only (no weights): the configuration is what is being refused.
    n = struct.unpack("<Q", model_bytes[:8])[0]
    meta = json.loads(model_bytes[8:8 + n])["__metadata__"]
    base = json.loads(meta["config"])

    def model_with(name, edit):
        cfg = json.loads(json.dumps(base))
        edit(cfg)
        put("model", name, safetensors({"__metadata__": dict(meta, config=json.dumps(cfg))}))
    model_with("huge_z_dim.safetensors", lambda c: c["guide"].update(z_dim=1 << 40))
    model_with("z_dim_at_limit.safetensors", lambda c: c["guide"].update(z_dim=65536))  # valid, but gigabytes
    model_with("z_dim_past_limit.safetensors", lambda c: c["guide"].update(z_dim=65537))
    model_with("huge_channels.safetensors", lambda c: c["guide"].update(channel_base=1 << 26, channel_max=65536,
                                                                         img_resolution=4096))
    model_with("huge_superres.safetensors", lambda c: c["superres"].update(resolution=1 << 20, knn=1 << 20))
    model_with("huge_encoder.safetensors", lambda c: c["encoder"].update(channels=[65536] * 64))
    # npy / npz: huge declared shapes, strands of no points (no bytes to bound their count), a deflated member
    # that claims more than deflate can expand, and a legitimate 2.4 MB array of zeros (deflated to ~3 kB; the
    # ctest fuzz_malloc_limit_is_enforced runs it under a 1 MB allocation limit).
    def npy(shape, body=b""):
        h = "{'descr': '<f4', 'fortran_order': False, 'shape': %s, }" % (shape,)
        h += " " * ((64 - (10 + len(h) + 1) % 64) % 64) + "\n"
        return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(h)) + h.encode() + body
    put("npy", "zero_points.npy", npy((1000000000, 0, 3)))
    put("npy", "points_overflow.npy", npy((1 << 40, 1 << 40, 3), b"\0" * 12))
    put("npz", "huge_shape.npz", zip_with_sizes([("strands.npy", npy((100000, 100000, 3), b"\0" * 16))],
                                                zipfile.ZIP_STORED))
    put("npz", "zero_points.npz", zip_with_sizes([("strands.npy", npy((1000000000, 0, 3)))], zipfile.ZIP_STORED))
    put("npz", "inflate_claim.npz", zip_with_sizes([("strands.npy", npy((2, 3, 3), b"\0" * 72))],
                                                   zipfile.ZIP_DEFLATED, claim=0xFFFFFFF0))
    put("npz", "zeros_2mb.npz", zip_with_sizes([("strands.npy", npy((2000, 100, 3), b"\0" * 2400000))],
                                               zipfile.ZIP_DEFLATED))
    put("npz", "many_members.npz", zip_with_sizes([("m%02d.npy" % i, npy((1, 2, 3), b"\0" * 24)) for i in range(40)],
                                                  zipfile.ZIP_DEFLATED))


if __name__ == "__main__":
    main()
