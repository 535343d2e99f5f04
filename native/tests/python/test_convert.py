"""The official-checkpoint converter (perm.convert, perm._pickle_reader): pickles built here with the official
structure (perm_pickles.py), no torch. PERM_REFERENCE §2, §4, §4.8."""
import hashlib
import json
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest

import perm
from perm import _pickle_reader as pr
from perm import convert as cv

import perm_pickles as pp

FILES = {"guide": "stylegan2-raw-texture.pkl", "superres": "unet-superres.pkl", "residual": "vae-res-texture.pkl"}


def read_st(path):
    """Independent safetensors reader: (name -> array, metadata, header dtypes)."""
    data = open(path, "rb").read()
    n = int.from_bytes(data[:8], "little")
    assert n % 8 == 0, "header is padded to 8 bytes"
    header = json.loads(data[8:8 + n])
    meta = header.pop("__metadata__", {})
    base = 8 + n
    out, dtypes, end = {}, {}, 0
    for name, h in header.items():
        b, e = h["data_offsets"]
        dt = {"F32": "<f4", "I64": "<i8"}[h["dtype"]]
        out[name] = np.frombuffer(data[base + b:base + e], dtype=dt).reshape(h["shape"])
        dtypes[name] = h["dtype"]
        end = max(end, e)
    assert base + end == len(data), "no trailing bytes"
    assert list(header) == sorted(header), "names are sorted"
    return out, meta, dtypes


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    src = tmp_path_factory.mktemp("ckpt")
    ref = pp.make_checkpoints(str(src))
    outs = {}
    for frame in ("blender", "perm"):
        out = src / f"model_{frame}.safetensors"
        report = cv.convert(str(src), str(out), frame=frame)
        tensors, meta, dtypes = read_st(out)
        outs[frame] = dict(report=report, tensors=tensors, meta=meta, dtypes=dtypes, path=str(out))
    return dict(src=src, ref=ref, **outs)


# ---- names, values, kinds --------------------------------------------------------------------------------

def test_every_tensor_lands_under_its_prefixed_official_name(converted):
    t = converted["perm"]["tensors"]
    expected = {f"{p}.{k}" for p, (ref, _) in converted["ref"].items() for k in ref}
    assert set(t) == expected, f"missing {sorted(expected - set(t))[:5]}, extra {sorted(set(t) - expected)[:5]}"
    for p, (ref, _) in converted["ref"].items():
        for k, v in ref.items():
            np.testing.assert_array_equal(t[f"{p}.{k}"], v.astype(t[f"{p}.{k}"].dtype), err_msg=f"{p}.{k}")
    for name in ("guide.backbone.mapping.fc0.weight", "guide.backbone.mapping.w_avg", "guide.backbone.synthesis.b4.const",
                 "guide.decoder.net.0.weight", "superres.backbone.inc.double_conv.0.weight", "residual.backbone.b4.const",
                 "residual.encoder.w_avg", "residual.mean", "residual.std", "residual.decoder.net.2.bias"):
        assert name in t, name


def test_guide_comes_from_g_ema_not_g(converted):
    ref, _ = converted["ref"]["guide"]
    got = converted["perm"]["tensors"]["guide.backbone.mapping.fc0.weight"]
    np.testing.assert_array_equal(got, ref["backbone.mapping.fc0.weight"])  # G holds G_ema + 1


def test_kinds_knn_index_int64_and_batch_counters_f32_scalars(converted):
    for frame in ("blender", "perm"):
        c = converted[frame]
        assert c["dtypes"]["superres.knn_index"] == "I64"
        np.testing.assert_array_equal(c["tensors"]["superres.knn_index"], converted["ref"]["superres"][0]["knn_index"])
        n = c["tensors"]["superres.backbone.inc.double_conv.1.num_batches_tracked"]
        assert n.shape == () and c["dtypes"]["superres.backbone.inc.double_conv.1.num_batches_tracked"] == "F32"
        assert float(n) == 1234.0
        others = {d for k, d in c["dtypes"].items() if k != "superres.knn_index"}
        assert others == {"F32"}
        assert c["tensors"]["guide.backbone.synthesis.b4.conv1.noise_strength"].shape == ()
        assert c["tensors"]["guide.strand_codec.blend_shapes"].shape == (10, 50, 6)
        assert c["tensors"]["residual.strand_codec.blend_shapes"].shape == (64, 50, 6)


def test_metadata_and_config(converted):
    for frame, units in (("blender", "m"), ("perm", "cm")):
        meta = converted[frame]["meta"]
        assert meta["format"] == "perm-model" and meta["version"] == "1"
        assert meta["frame"] == frame and meta["units"] == units and meta["metrics"] == "{}"
        assert "licen" in meta["licence"].lower() and "Adobe" in meta["licence"]
        for name in FILES.values():
            digest = hashlib.sha256(open(converted["src"] / name, "rb").read()).hexdigest()
            assert f"{name} sha256 {digest}" in meta["source"]
        cfg = json.loads(meta["config"])
        assert cfg["name"] == "custom"  # small sizes are not the paper's
        assert cfg["guide"] == pp.SMALL_GUIDE
        assert cfg["superres"] == pp.SMALL_SUPERRES
        assert cfg["residual"] == pp.SMALL_RESIDUAL
        assert cfg["encoder"] == pp.SMALL_ENCODER
        assert cfg["truncation_cutoff"] == -1
        np.testing.assert_allclose(cfg["scalp"]["bounds"], [0.1870, 0.8018, 0.4011, 0.8047])
    # official centroid (0, 0, -4.7434865) cm -> (x, -z, y)/100 m
    np.testing.assert_allclose(json.loads(converted["blender"]["meta"]["config"])["scalp"]["centroid"],
                               [0.0, 0.047434865, 0.0], atol=1e-12)
    np.testing.assert_allclose(json.loads(converted["perm"]["meta"]["config"])["scalp"]["centroid"],
                               [0.0, 0.0, -4.7434865], atol=1e-12)


def test_report_lists_what_was_dropped(converted):
    dropped = converted["blender"]["report"]["dropped"]
    for item in ("stylegan2-raw-texture.pkl: D", "stylegan2-raw-texture.pkl: G ", "stylegan2-raw-texture.pkl: augment_pipe",
                 "stylegan2-raw-texture.pkl: training_set_kwargs", "vae-res-texture.pkl: G.scratch"):
        assert any(d.startswith(item) for d in dropped), (item, dropped)
    assert not any(k.endswith("scratch") for k in converted["blender"]["tensors"])
    params = converted["blender"]["report"]["parameters"]
    for p, (ref, names) in converted["ref"].items():
        assert params[p] == sum(ref[k].size for k in names)


# ---- the frame conversion is exact ---------------------------------------------------------------------

def decode(mean, basis, coeffs):
    """Official strand decode (§2.2, §2.4) in float64: coeffs [N,K] -> root-relative points [N,100,3]."""
    f = mean[0].astype(np.float64) + np.einsum("nk,kfc->nfc", coeffs, basis.astype(np.float64))
    x = np.fft.irfft(f[..., :3] + 1j * f[..., 3:], n=99, axis=1, norm="ortho")
    return np.concatenate([np.zeros((len(coeffs), 1, 3)), x], axis=1)


def to_ours(points_cm):
    return np.stack([points_cm[..., 0], -points_cm[..., 2], points_cm[..., 1]], axis=-1) / 100.0


@pytest.mark.parametrize("prefix", ["guide", "superres", "residual"])
def test_converted_codec_decodes_to_the_frame_transformed_strand(converted, prefix):
    ref, _ = converted["ref"][prefix]
    t = converted["blender"]["tensors"]
    mean_o, basis_o = ref["strand_codec.mean_shape"], ref["strand_codec.blend_shapes"]
    mean_c, basis_c = t[f"{prefix}.strand_codec.mean_shape"], t[f"{prefix}.strand_codec.blend_shapes"]
    c = np.random.default_rng(1).standard_normal((7, basis_o.shape[0])) * 5
    want = to_ours(decode(mean_o, basis_o, c))
    got = decode(mean_c, basis_c, c / 100.0)  # every coefficient becomes c/100
    np.testing.assert_allclose(got, want, atol=1e-6 * np.abs(want).max())
    b = basis_c.reshape(basis_c.shape[0], -1).astype(np.float64)
    np.testing.assert_allclose(b @ b.T, np.eye(len(b)), atol=1e-5)  # rows stay orthonormal


def softplus(x):
    return np.where(x > 20, x, np.log1p(np.exp(np.minimum(x, 20))))


def pca_head(t, prefix, feats):
    """PCADecoder (§4.6) with the equalised-lr gains: feats [N,C] -> (mask logit [N], coeffs [N,C])."""
    w0, b0 = t[prefix + "net.0.weight"].astype(np.float64), t[prefix + "net.0.bias"]
    w2, b2 = t[prefix + "net.2.weight"].astype(np.float64), t[prefix + "net.2.bias"]
    h = softplus(feats @ (w0 / np.sqrt(w0.shape[1])).T + b0)
    out = h @ (w2 / np.sqrt(w2.shape[1])).T + b2
    return out[:, 0], out[:, 1:]


def test_guide_head_outputs_frame_transformed_strands(converted):
    ref, _ = converted["ref"]["guide"]
    t = {k[len("guide."):]: v for k, v in converted["blender"]["tensors"].items() if k.startswith("guide.")}
    feats = np.random.default_rng(2).standard_normal((9, 10))
    logit_o, c_o = pca_head(ref, "decoder.", feats)
    logit_c, c_c = pca_head(t, "decoder.", feats)
    np.testing.assert_allclose(logit_c, logit_o, rtol=1e-6, atol=1e-6)  # the mask is unchanged
    want = to_ours(decode(ref["strand_codec.mean_shape"], ref["strand_codec.blend_shapes"], c_o))
    got = decode(t["strand_codec.mean_shape"], t["strand_codec.blend_shapes"], c_c)
    np.testing.assert_allclose(got, want, atol=1e-5 * np.abs(want).max())


def test_superres_sees_and_makes_official_coefficients(converted):
    ref, _ = converted["ref"]["superres"]
    t = converted["blender"]["tensors"]
    rng = np.random.default_rng(3)
    # first conv: a 3x3 patch of (10 guide coefficients, mask) gives the same response in both frames
    coeff, mask = rng.standard_normal((10, 3, 3)) * 20, rng.uniform(-1, 1, (1, 3, 3))
    w_o = ref["backbone.inc.double_conv.0.weight"].astype(np.float64)
    w_c = t["superres.backbone.inc.double_conv.0.weight"].astype(np.float64)
    r_o = np.einsum("oikl,ikl->o", w_o, np.concatenate([coeff, mask]))
    r_c = np.einsum("oikl,ikl->o", w_c, np.concatenate([coeff / 100, mask]))
    np.testing.assert_allclose(r_c, r_o, rtol=1e-5, atol=1e-5 * np.abs(r_o).max())
    # last conv: 4 raw blend weights unchanged, the 10 correction channels / 100; blend = Σ guide·w + residual
    h = rng.standard_normal(4)
    y_o = ref["backbone.outc.conv.weight"][:, :, 0, 0] @ h + ref["backbone.outc.conv.bias"]
    y_c = t["superres.backbone.outc.conv.weight"][:, :, 0, 0] @ h + t["superres.backbone.outc.conv.bias"]
    np.testing.assert_allclose(y_c[:4], y_o[:4], rtol=1e-5, atol=1e-6)
    guide = rng.standard_normal((4, 10)) * 20  # the 4 neighbour guide texels' coefficients (official)
    blend_o = y_o[:4] @ guide + y_o[4:]
    blend_c = y_c[:4] @ (guide / 100) + y_c[4:]
    np.testing.assert_allclose(blend_c, blend_o / 100, rtol=1e-5, atol=1e-7 * np.abs(blend_o).max())


def test_residual_denormalisation_and_encoder_input(converted):
    ref, _ = converted["ref"]["residual"]
    t = converted["blender"]["tensors"]
    feat = np.random.default_rng(4).standard_normal((1, 54, 1, 1))
    res_o = feat * ref["std"] + ref["mean"]
    res_c = feat * t["residual.std"] + t["residual.mean"]
    np.testing.assert_allclose(res_c, res_o / 100, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose((res_c - t["residual.mean"]) / t["residual.std"],
                               (res_o - ref["mean"]) / ref["std"], rtol=1e-5, atol=1e-6)
    # coefficient channels of the residual head itself are unchanged (the de-normalisation carries the scale)
    np.testing.assert_array_equal(t["residual.decoder.net.2.weight"], ref["decoder.net.2.weight"])


def test_frame_perm_keeps_every_tensor(converted):
    t = converted["perm"]["tensors"]
    for p, (ref, _) in converted["ref"].items():
        for k in ("strand_codec.mean_shape", "decoder.net.2.weight" if p != "superres" else "backbone.outc.conv.bias"):
            np.testing.assert_array_equal(t[f"{p}.{k}"], ref[k])


# ---- failures ------------------------------------------------------------------------------------------

def _make(tmp_path, **kw):
    src = tmp_path / "ckpt"
    src.mkdir(parents=True)
    pp.make_checkpoints(str(src), **kw)
    return src


def test_truncated_pickles_fail_with_the_file_named(tmp_path):
    src = _make(tmp_path)
    data = (src / FILES["superres"]).read_bytes()
    for frac in (0.02, 0.3, 0.7, 0.999):
        (src / FILES["superres"]).write_bytes(data[: int(len(data) * frac)])
        with pytest.raises(ValueError, match="unet-superres.pkl"):
            cv.convert(str(src), str(tmp_path / "out.safetensors"))
        assert not (tmp_path / "out.safetensors").exists()
    (src / FILES["superres"]).write_bytes(b"")
    with pytest.raises(ValueError, match="unet-superres.pkl: truncated or corrupt"):
        cv.convert(str(src), str(tmp_path / "out.safetensors"))
    assert os.listdir(tmp_path) == ["ckpt"], "no temporary file is left behind"


def test_missing_g_ema_is_named(tmp_path):
    src = _make(tmp_path)
    (src / FILES["guide"]).write_bytes(pp.dumps({"G": None, "D": None, "training_set_kwargs": pp.easydict(a=1)}))
    with pytest.raises(cv.ConversionError, match=r"stylegan2-raw-texture.pkl: no key 'G_ema'"):
        cv.convert(str(src), str(tmp_path / "out.safetensors"))
    (src / FILES["guide"]).write_bytes(pp.dumps([1, 2, 3]))
    with pytest.raises(cv.ConversionError, match="top level is a list"):
        cv.convert(str(src), str(tmp_path / "out.safetensors"))


def test_shape_mismatch_names_file_key_and_shapes(tmp_path):
    def mutate(prefix, tensors, params):
        if prefix == "guide":
            tensors["backbone.synthesis.b8.conv0.weight"] = np.zeros((16, 16, 3, 2), np.float32)
    src = _make(tmp_path, mutate=mutate)
    with pytest.raises(cv.ConversionError) as e:
        cv.convert(str(src), str(tmp_path / "out.safetensors"))
    msg = str(e.value)
    assert "stylegan2-raw-texture.pkl: G_ema.backbone.synthesis.b8.conv0.weight" in msg
    assert "[16, 16, 3, 2]" in msg and "[16, 16, 3, 3]" in msg


def test_missing_key_is_named(tmp_path):
    src = _make(tmp_path, mutate=lambda p, t, _: t.pop("knn_index") if p == "superres" else None)
    with pytest.raises(cv.ConversionError, match=r"unet-superres.pkl: G.knn_index: missing"):
        cv.convert(str(src), str(tmp_path / "out.safetensors"))


def test_wrong_kinds_are_named(tmp_path):
    def float_knn(prefix, tensors, params):
        if prefix == "superres":
            tensors["knn_index"] = tensors["knn_index"].astype(np.float32)
    with pytest.raises(cv.ConversionError, match=r"G.knn_index: dtype float32, expected an integer index"):
        cv.convert(str(_make(tmp_path / "a", mutate=float_knn)), str(tmp_path / "out.safetensors"))

    def int_weight(prefix, tensors, params):
        if prefix == "residual":
            tensors["encoder.fc.bias"] = tensors["encoder.fc.bias"].astype(np.int64)
    with pytest.raises(cv.ConversionError, match=r"vae-res-texture.pkl: G.encoder.fc.bias: dtype int64"):
        cv.convert(str(_make(tmp_path / "b", mutate=int_weight)), str(tmp_path / "out.safetensors"))

    def bad_knn(prefix, tensors, params):
        if prefix == "superres":
            tensors["knn_index"][5] = 64  # the 8x8 guide has texels 0..63
    with pytest.raises(cv.ConversionError, match=r"knn_index: entries in \[0, 64\], expected guide texel indices"):
        cv.convert(str(_make(tmp_path / "c", mutate=bad_knn)), str(tmp_path / "out.safetensors"))


def test_unknown_tensor_is_dropped_and_reported(tmp_path):
    def extra(prefix, tensors, params):
        if prefix == "residual":
            tensors["encoder.extra_buffer"] = np.ones(3, np.float32)
    src = _make(tmp_path, mutate=extra)
    report = cv.convert(str(src), str(tmp_path / "out.safetensors"))
    assert any("G.encoder.extra_buffer (not part of the converted architecture)" in d for d in report["dropped"])
    assert "residual.encoder.extra_buffer" not in read_st(tmp_path / "out.safetensors")[0]


def test_never_overwrites_without_force(tmp_path):
    src = _make(tmp_path)
    out = tmp_path / "model.safetensors"
    out.write_bytes(b"precious")
    with pytest.raises(FileExistsError, match="--force"):
        cv.convert(str(src), str(out))
    assert out.read_bytes() == b"precious"
    env = dict(os.environ)
    r = subprocess.run([sys.executable, "-m", "perm.convert", str(src), str(out)], capture_output=True, text=True,
                       env=env)
    assert r.returncode == 1 and "exists" in r.stderr and out.read_bytes() == b"precious"
    r = subprocess.run([sys.executable, "-m", "perm.convert", str(src), str(out), "--force"], capture_output=True,
                       text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert "configuration 'custom'" in r.stdout and "dropped" in r.stdout
    assert read_st(out)[1]["format"] == "perm-model"


def test_cli_takes_three_paths_and_prints_json(tmp_path):
    src = _make(tmp_path)
    out = tmp_path / "m.safetensors"
    paths = [str(src / FILES[k]) for k in ("guide", "superres", "residual")]
    r = subprocess.run([sys.executable, "-m", "perm.convert", *paths, str(out), "--frame", "perm", "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert report["frame"] == "perm" and report["tensors"] == len(read_st(out)[0])
    assert read_st(out)[1]["units"] == "cm"


def test_classic_affine_is_detected(tmp_path):
    src = _make(tmp_path, guide=dict(pp.SMALL_GUIDE, affine="classic"))
    report = cv.convert(str(src), str(tmp_path / "out.safetensors"))
    assert report["config"]["guide"]["affine"] == "classic"
    assert report["config"]["residual"]["affine"] == "stylesplit"
    assert "guide.backbone.synthesis.b8.conv0.affine.weight" in read_st(tmp_path / "out.safetensors")[0]


def test_scalp_map_from_the_pickle_when_it_has_one(tmp_path):
    src = _make(tmp_path, guide_training_set_kwargs={"scalp_bounds": [0.2, 0.8, 0.4, 0.9], "centroid": [1.0, 2.0, -3.0]})
    scalp = cv.convert(str(src), str(tmp_path / "out.safetensors"))["config"]["scalp"]
    assert scalp["bounds"] == [0.2, 0.8, 0.4, 0.9]
    np.testing.assert_allclose(scalp["centroid"], [0.01, 0.03, 0.02])  # (x, -z, y) / 100


def test_paper_name_only_when_every_size_is_the_papers(tmp_path, monkeypatch):
    src = _make(tmp_path)
    small = {"guide": pp.SMALL_GUIDE, "superres": pp.SMALL_SUPERRES, "residual": pp.SMALL_RESIDUAL,
             "encoder": pp.SMALL_ENCODER}
    monkeypatch.setattr(cv, "PAPER_CONFIG", small)
    report = cv.convert(str(src), str(tmp_path / "a.safetensors"))
    assert report["config"]["name"] == "paper"
    assert any("trainable parameters, the paper has" in w for w in report["warnings"])
    monkeypatch.setattr(cv, "PAPER_CONFIG", dict(small, encoder=dict(pp.SMALL_ENCODER, se_reduction=2)))
    assert cv.convert(str(src), str(tmp_path / "b.safetensors"))["config"]["name"] == "custom"


def test_paper_key_set_matches_the_reference_tables():
    # Two independent descriptions (the converter's and this fixture's, from PERM_REFERENCE §4) agree on
    # every name and shape of the paper networks, and give the published parameter counts.
    g = pp.guide_shapes(pp.PAPER_GUIDE) + pp.codec_shapes(10)
    s = pp.superres_shapes(pp.PAPER_SUPERRES) + pp.codec_shapes(10)
    r = pp.residual_shapes(pp.PAPER_RESIDUAL, pp.PAPER_ENCODER) + pp.codec_shapes(64)
    assert pp.parameter_count(g) == 26_267_066
    assert pp.parameter_count(s) == 17_268_430
    assert pp.parameter_count(r) == 55_061_694
    P = cv.PAPER_CONFIG
    for shapes, spec in ((g, cv.guide_spec(P["guide"], 10)), (s, cv.superres_spec(P["superres"], 10)),
                         (r, cv.residual_spec(P["residual"], P["encoder"], 64))):
        assert {n: tuple(sh) for n, sh, _ in shapes} == {n: tuple(sh) for n, (sh, _) in spec.items()}


# ---- the pickle reader ---------------------------------------------------------------------------------

def test_zip_serialised_storages_read_like_legacy_ones(tmp_path):
    src = _make(tmp_path, fmt="zip")
    cv.convert(str(src), str(tmp_path / "z.safetensors"), frame="perm")
    src2 = tmp_path / "legacy"
    src2.mkdir()
    pp.make_checkpoints(str(src2))
    cv.convert(str(src2), str(tmp_path / "l.safetensors"), frame="perm")
    a, b = read_st(tmp_path / "z.safetensors")[0], read_st(tmp_path / "l.safetensors")[0]
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_reader_rebuilds_views_strides_and_dtypes():
    flat = np.arange(24, dtype=np.float32)
    st = pp.storage(flat)
    rebuild = pp.GlobalRef("torch._utils", "_rebuild_tensor_v2")
    view = pp.Reduced(rebuild, (st, 2, (3, 4), (1, 3), False, None))  # a transposed view at offset 2
    whole = pp.Reduced(rebuild, (st, 0, (24,), (1,), False, None))
    ints = pp.tensor(np.arange(5, dtype=np.int64))
    got = pr.load_pickle_bytes(pp.dumps([view, whole, ints]), "t.pkl")
    np.testing.assert_array_equal(got[0], flat[2:14].reshape(4, 3).T)
    np.testing.assert_array_equal(got[1], flat)
    assert got[2].dtype == np.int64 and list(got[2]) == [0, 1, 2, 3, 4]
    bad = pp.Reduced(rebuild, (st, 20, (3, 4), (1, 3), False, None))  # reaches past the storage end
    with pytest.raises(pr.PickleFormatError, match="t.pkl: _rebuild_tensor_v2: .* reaches element"):
        pr.load_pickle_bytes(pp.dumps(bad), "t.pkl")


def test_reader_rejects_corrupt_torch_blobs():
    blob = pp.legacy_blob(np.arange(6, dtype=np.float32))
    load = pp.GlobalRef("torch.storage", "_load_from_bytes")
    for cut, msg in ((len(blob) - 4, "truncated"), (30, "torch blob"), (5, "torch blob")):
        with pytest.raises(pr.PickleFormatError, match=f"b.pkl: .*{msg}"):
            pr.load_pickle_bytes(pp.dumps(pp.Reduced(load, (blob[:cut],))), "b.pkl")
    with pytest.raises(pr.PickleFormatError, match="magic number"):
        pr.load_pickle_bytes(pp.dumps(pp.Reduced(load, (pickle.dumps(12345, 2) + blob[20:],))), "b.pkl")


def test_corrupted_bytes_give_a_clean_error_or_a_valid_tree(tmp_path):
    src = _make(tmp_path)
    data = (src / FILES["superres"]).read_bytes()
    rng = np.random.default_rng(5)
    for _ in range(60):
        b = bytearray(data)
        for pos in rng.integers(0, len(b), size=rng.integers(1, 4)):
            b[pos] = rng.integers(0, 256)
        try:
            top = pr.load_pickle_bytes(bytes(b), "flip.pkl")
            if isinstance(top, dict) and "G" in top:
                pr.state_dict(top["G"], "flip.pkl")
        except pr.PickleFormatError as e:
            assert str(e).startswith("flip.pkl")


def test_reader_never_imports_or_runs_what_the_pickle_names(tmp_path):
    marker = tmp_path / "ran"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))
    obj = pr.load_pickle_bytes(pickle.dumps(Evil()), "evil.pkl")
    assert isinstance(obj, pr.Stub) and not marker.exists()
    src = "import os\nos.system('touch %s')\n" % marker
    meta = {"type": "class", "version": 6, "module_src": src, "class_name": "X", "state": {}}
    obj = pr.load_pickle_bytes(pp.dumps(pp.Reduced(pp.GlobalRef("torch_utils.persistence",
                                                                "_reconstruct_persistent_obj"), (meta,))), "p.pkl")
    assert isinstance(obj, pr.PersistentObject) and obj.module_src == src and not marker.exists()
    assert "torch" not in sys.modules or not hasattr(sys.modules["torch"], "_reconstruct_persistent_obj")


# ---- the native side -----------------------------------------------------------------------------------

def test_native_safetensors_reader_reads_the_model_file(converted):
    if not hasattr(perm.io, "read_safetensors"):
        pytest.skip("perm.io.read_safetensors is not in this build")
    tensors, meta = perm.io.read_safetensors(converted["blender"]["path"])
    mine = converted["blender"]["tensors"]
    assert set(tensors) == set(mine) and meta == converted["blender"]["meta"]
    assert tensors["superres.knn_index"].dtype == np.int64
    np.testing.assert_array_equal(tensors["residual.std"], mine["residual.std"])


def test_converted_small_model_loads_and_generates(converted, assets_dir):
    head = perm.Head.load(str(assets_dir / "head"))
    model = perm.Model.load(converted["blender"]["path"], str(assets_dir / "head"))
    assert model.metadata["source"] == converted["blender"]["meta"]["source"]
    assert list(model.parameter_counts()) == [converted["blender"]["report"]["parameters"][k]
                                              for k in ("guide", "superres", "residual")]
    assert (model.theta_ws, model.beta_ws) == (4, 6)  # 8² guide, 16² residual (w-index sharing)
    theta, beta = model.sample(0)
    roots = np.asarray(head.sample_roots(50, 1)[0], np.float32)
    out = model.generate(theta, beta, roots, filter=False)
    assert out.strands.num_strands == 50 and out.strands.num_points == 50 * 100
    assert np.isfinite(out.strands.points).all() and np.isfinite(out.texture).all()
    with pytest.raises(ValueError, match="frame 'perm'"):  # the debugging frame is not a loadable model
        perm.Model.load(converted["perm"]["path"], str(assets_dir / "head"))


# ---- sizes and shapes the pickle declares (issue 30, classes 2 and 3) ----
def test_a_stride_0_view_is_refused_before_it_is_expanded():
    storage = pr.Storage(np.dtype("<f4"), 4, "0", "cpu")
    storage.array = np.arange(4, dtype=np.float32)
    reader = pr._Reader("tiny.pkl")
    # a legitimate non-contiguous view (a transpose) still reads, and small expansions too
    t = reader.rebuild_tensor_v2(storage, 0, (2, 2), (1, 2))
    np.testing.assert_array_equal(t, [[0, 2], [1, 3]])
    np.testing.assert_array_equal(reader.rebuild_tensor_v2(storage, 0, (3, 4), (0, 1)), np.tile(np.arange(4), (3, 1)))
    # 2^31 elements viewed out of 4 (8 GiB once materialised): refused with the file named, nothing allocated
    with pytest.raises(pr.PickleFormatError, match=r"tiny.pkl: .*views 2147483648 elements of a storage of 4"):
        reader.rebuild_tensor_v2(storage, 0, (1 << 31,), (0,))


def test_kwargs_reusing_one_list_deeply_are_read_once_not_as_a_tree():
    inner = [1.0, "x"]
    for _ in range(40):  # 2^40 leaves as a tree, 41 distinct lists
        inner = [inner, inner]
    data = pickle.dumps({"layers": inner}, protocol=2)
    assert len(data) < 2000
    loaded = pr.load_pickle_bytes(data, "kw.pkl")
    plain = pr._plain(loaded)
    node, levels = plain["layers"], 0
    while isinstance(node, list) and len(node) == 2 and isinstance(node[0], list):
        assert node[0] is node[1], "a shared sublist stays one object"
        node, levels = node[0], levels + 1
    assert levels == 40 and node == [1.0, "x"]
    # nesting past the bound is an error naming it, not a recursion error
    deep = []
    for _ in range(pr.MAX_PLAIN_DEPTH + 5):
        deep = [deep]
    with pytest.raises(pr.PickleFormatError, match="nested deeper than"):
        pr._plain({"a": deep})
