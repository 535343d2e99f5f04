"""Converter: the three official Perm network pickles -> our model file (safetensors).

Usage::

    python3 -m perm.convert SRC_DIR OUT.safetensors [--frame blender|perm] [--force]
    python3 -m perm.convert RAW_TEX.pkl SUPERRES.pkl VAE.pkl OUT.safetensors

SRC_DIR holds ``stylegan2-raw-texture.pkl`` (key ``G_ema``), ``unet-superres.pkl`` (key ``G``) and
``vae-res-texture.pkl`` (key ``G``), as released by the Perm authors (PERM_REFERENCE §3.7, §4.8). The pickles
are read by :mod:`perm._pickle_reader`: no torch, and nothing from the pickles is imported or executed.

Output tensors (all F32 except ``superres.knn_index``, I64): ``guide.<G_ema state dict>``,
``superres.<G state dict>`` (BN ``num_batches_tracked`` as F32 scalars), ``residual.<G state dict>``, under the
official parameter names. ``__metadata__``: format, version, frame, units, licence, source (file names +
sha256), metrics ("{}") and config (JSON: sizes of the three networks and the encoder, the scalp map).

Frame (default ``blender``): official cm, +Y up, face +Z -> ours p = (x, -z, y)/100, applied exactly:
each codec's mean and blend shapes are rotated (and the mean scaled by 1/100), so every coefficient becomes
c/100; then every network output that is a coefficient is scaled by 1/100 and every input that is one by 100
(guide PCA head rows 1..K, U-Net input channels 0..K-1 and residual output rows, VAE mean/std).
``--frame perm`` keeps the official frame (cm) for debugging.
"""
from __future__ import annotations

import argparse
import collections
import hashlib
import json
import math
import os
import sys
import tempfile

import numpy as np

from . import _pickle_reader as pr

GUIDE_FILE = "stylegan2-raw-texture.pkl"
SUPERRES_FILE = "unet-superres.pkl"
RESIDUAL_FILE = "vae-res-texture.pkl"
# (output prefix, default file name, network key in the pickle)
NETWORKS = (("guide", GUIDE_FILE, "G_ema"), ("superres", SUPERRES_FILE, "G"), ("residual", RESIDUAL_FILE, "G"))

FREQ_BINS = 50  # rfft bins of a 99-point strand
FEATURE_COLS = 6  # Re x, Re y, Re z, Im x, Im y, Im z

# The official scalp map (PERM_REFERENCE §5.1, §5.4), official frame (cm).
OFFICIAL_CENTROID_CM = (0.0, 0.0, -4.7434865)
OFFICIAL_SCALP_BOUNDS = (0.1870, 0.8018, 0.4011, 0.8047)

# Every size of the published networks (PERM_REFERENCE §4.2, §4.4, §4.5).
PAPER_CONFIG = {
    "guide": {"z_dim": 512, "w_dim": 512, "mapping_layers": 4, "mapping_lr_mul": 0.01, "img_resolution": 32,
              "img_channels": 10, "channel_base": 32768, "channel_max": 512, "affine": "stylesplit",
              "decoder_hidden": 64},
    "superres": {"guide_channels": 10, "guide_resolution": 32, "resolution": 256, "knn": 4, "base_channels": 64},
    "residual": {"z_dim": 512, "w_dim": 512, "mapping_layers": 0, "mapping_lr_mul": 0.01, "img_resolution": 256,
                 "img_channels": 54, "channel_base": 32768, "channel_max": 512, "affine": "stylesplit",
                 "decoder_hidden": 64},
    "encoder": {"in_channels": 55, "embed_channels": 64, "channels": [128, 256, 512, 512], "pool": 4, "w_dim": 512,
                "se_reduction": 16, "fc_lr_mul": 0.01},
}
PAPER_PARAMETER_COUNTS = {"guide": 26_267_066, "superres": 17_268_430, "residual": 55_061_694}

LICENCE = (
    "Converted from the official Perm checkpoints (He et al., ICLR 2025, github.com/c-he/perm). The weights are "
    "the Perm authors' work and their terms apply, not this project's licence: the Perm code is MIT-licensed, "
    "and the authors state that models trained on Adobe internal data need an individual licence from them. "
    "Perm Hair ships no official weights; the user brings the checkpoints and is responsible for complying "
    "with their licence.")


class ConversionError(ValueError):
    """A checkpoint does not have the structure, keys, shapes or kinds the converter expects."""


# ---- expected state dicts (names -> shape, kind), built from a configuration ----------------------------

FLOAT, INDEX, COUNT = "float", "index", "count"  # kinds: float tensor, integer index, BN batch counter


def _bn(spec, prefix, c):
    spec[prefix + "weight"] = ((c,), FLOAT)
    spec[prefix + "bias"] = ((c,), FLOAT)
    spec[prefix + "running_mean"] = ((c,), FLOAT)
    spec[prefix + "running_var"] = ((c,), FLOAT)
    spec[prefix + "num_batches_tracked"] = ((), COUNT)


def _channels(cfg, res):
    return min(cfg["channel_base"] // res, cfg["channel_max"])


def _affine(spec, prefix, cfg, c):
    if cfg["affine"] == "stylesplit":
        spec[prefix + "affine.proj.weight"] = ((3 * c, cfg["w_dim"]), FLOAT)
        spec[prefix + "affine.proj.bias"] = ((3 * c,), FLOAT)
    else:
        spec[prefix + "affine.weight"] = ((c, cfg["w_dim"]), FLOAT)
        spec[prefix + "affine.bias"] = ((c,), FLOAT)


def _synthesis_spec(spec, prefix, cfg):
    res = 4
    while res <= cfg["img_resolution"]:
        b = f"{prefix}b{res}."
        cout = _channels(cfg, res)
        if res == 4:
            spec[b + "const"] = ((cout, 4, 4), FLOAT)
        layers = [("conv1", cout)] if res == 4 else [("conv0", _channels(cfg, res // 2)), ("conv1", cout)]
        for name, cin in layers:
            lp = b + name + "."
            _affine(spec, lp, cfg, cin)
            spec[lp + "weight"] = ((cout, cin, 3, 3), FLOAT)
            spec[lp + "bias"] = ((cout,), FLOAT)
            spec[lp + "noise_strength"] = ((), FLOAT)
            spec[lp + "resample_filter"] = ((4, 4), FLOAT)
            spec[lp + "noise_const"] = ((res, res), FLOAT)
        _affine(spec, b + "torgb.", cfg, cout)
        spec[b + "torgb.weight"] = ((cfg["img_channels"], cout, 1, 1), FLOAT)
        spec[b + "torgb.bias"] = ((cfg["img_channels"],), FLOAT)
        spec[b + "resample_filter"] = ((4, 4), FLOAT)
        res *= 2


def _decoder_spec(spec, prefix, channels, hidden):
    spec[prefix + "net.0.weight"] = ((hidden, channels), FLOAT)
    spec[prefix + "net.0.bias"] = ((hidden,), FLOAT)
    spec[prefix + "net.2.weight"] = ((channels + 1, hidden), FLOAT)
    spec[prefix + "net.2.bias"] = ((channels + 1,), FLOAT)


def _codec_spec(spec, k):
    spec["strand_codec.mean_shape"] = ((1, FREQ_BINS, FEATURE_COLS), FLOAT)
    spec["strand_codec.blend_shapes"] = ((k, FREQ_BINS, FEATURE_COLS), FLOAT)


def guide_spec(cfg, codec_k):
    """Expected G_ema state dict of RawNeuralTexture for `cfg` (a PAPER_CONFIG['guide']-like dict)."""
    spec = collections.OrderedDict()
    for i in range(cfg["mapping_layers"]):
        cin = cfg["z_dim"] if i == 0 else cfg["w_dim"]
        spec[f"backbone.mapping.fc{i}.weight"] = ((cfg["w_dim"], cin), FLOAT)
        spec[f"backbone.mapping.fc{i}.bias"] = ((cfg["w_dim"],), FLOAT)
    spec["backbone.mapping.w_avg"] = ((cfg["w_dim"],), FLOAT)
    _synthesis_spec(spec, "backbone.synthesis.", cfg)
    _decoder_spec(spec, "decoder.", cfg["img_channels"], cfg["decoder_hidden"])
    _codec_spec(spec, codec_k)
    return spec


def _double_conv_spec(spec, prefix, cin, cout, mid):
    spec[prefix + "double_conv.0.weight"] = ((mid, cin, 3, 3), FLOAT)
    _bn(spec, prefix + "double_conv.1.", mid)
    spec[prefix + "double_conv.3.weight"] = ((cout, mid, 3, 3), FLOAT)
    _bn(spec, prefix + "double_conv.4.", cout)


def superres_spec(cfg, codec_k):
    """Expected G state dict of NeuralTextureSuperRes (hybrid, bilinear U-Net) for `cfg`."""
    spec = collections.OrderedDict()
    b, k, g = cfg["base_channels"], cfg["knn"], cfg["guide_channels"]
    _double_conv_spec(spec, "backbone.inc.", g + 1, b, b)
    widths = [b, 2 * b, 4 * b, 8 * b, 8 * b]  # bilinear: the bottom level keeps 16b/2 channels
    for i in range(1, 5):
        _double_conv_spec(spec, f"backbone.down{i}.maxpool_conv.1.", widths[i - 1], widths[i], widths[i])
    ups = [(16 * b, 4 * b, 8 * b), (8 * b, 2 * b, 4 * b), (4 * b, b, 2 * b), (2 * b, b, b)]  # (in, out, mid)
    for i, (cin, cout, mid) in enumerate(ups, start=1):
        _double_conv_spec(spec, f"backbone.up{i}.conv.", cin, cout, mid)
    spec["backbone.outc.conv.weight"] = ((k + g, b, 1, 1), FLOAT)
    spec["backbone.outc.conv.bias"] = ((k + g,), FLOAT)
    spec["knn_index"] = ((cfg["resolution"] * cfg["resolution"] * k,), INDEX)
    _codec_spec(spec, codec_k)
    return spec


def residual_spec(cfg, enc, codec_k):
    """Expected G state dict of ResNeuralTexture (synthesis under backbone., encoder, PCA head, mean/std)."""
    spec = collections.OrderedDict()
    _synthesis_spec(spec, "backbone.", cfg)
    e = "encoder."
    spec[e + "embed.0.weight"] = ((enc["embed_channels"], enc["in_channels"], 3, 3), FLOAT)
    _bn(spec, e + "embed.1.", enc["embed_channels"])
    spec[e + "embed.2.weight"] = ((enc["embed_channels"],), FLOAT)
    cin = enc["embed_channels"]
    for i, cout in enumerate(enc["channels"]):
        p = f"{e}conv{i}."
        if cin != cout:
            spec[p + "shortcut.0.weight"] = ((cout, cin, 1, 1), FLOAT)
            _bn(spec, p + "shortcut.1.", cout)
        _bn(spec, p + "conv.0.", cin)
        spec[p + "conv.1.weight"] = ((cout, cin, 3, 3), FLOAT)
        spec[p + "conv.2.weight"] = ((cout,), FLOAT)
        spec[p + "conv.3.weight"] = ((cout, cout, 3, 3), FLOAT)
        _bn(spec, p + "conv.4.", cout)
        spec[p + "conv.5.fc1.weight"] = ((cout // enc["se_reduction"], cout, 1, 1), FLOAT)
        spec[p + "conv.5.fc2.weight"] = ((cout, cout // enc["se_reduction"], 1, 1), FLOAT)
        cin = cout
    spec[e + "fc.weight"] = ((2 * enc["w_dim"], cin * enc["pool"] ** 2), FLOAT)
    spec[e + "fc.bias"] = ((2 * enc["w_dim"],), FLOAT)
    spec[e + "w_avg"] = ((enc["w_dim"],), FLOAT)
    _decoder_spec(spec, "decoder.", cfg["img_channels"], cfg["decoder_hidden"])
    spec["mean"] = ((1, cfg["img_channels"], 1, 1), FLOAT)
    spec["std"] = ((1, cfg["img_channels"], 1, 1), FLOAT)
    _codec_spec(spec, codec_k)
    return spec


# ---- reading the configuration from a pickled network ----------------------------------------------------

def _first(*values):
    for v in values:
        if v is not None:
            return v
    return None


def _get(d, *path):
    for p in path:
        if not isinstance(d, dict) or p not in d:
            return None
        d = d[p]
    return d


def _attr(module, name):
    state = pr.module_state(module) if module is not None else None
    return state.get(name) if state else None


class _Network:
    """One network read from one pickle: its state dict and where it came from (for messages)."""

    def __init__(self, prefix, path, key, module):
        self.prefix, self.path, self.key, self.module = prefix, path, key, module
        self.file = os.path.basename(path)
        self.tensors, self.params, self.non_persistent = pr.state_dict(module, path)

    def where(self, name):
        return f"{self.path}: {self.key}.{name}"

    def shape(self, name):
        t = self.tensors.get(name)
        if t is None:
            raise ConversionError(f"{self.where(name)}: missing (needed to read the network's configuration)")
        return t.shape

    def int_value(self, value, what):
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or int(value) <= 0:
            raise ConversionError(f"{self.path}: {self.key} {what} = {value!r}, expected a positive integer")
        return int(value)

    def float_value(self, value, what):
        if value is None:
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
                or not math.isfinite(float(value)) or float(value) <= 0:
            raise ConversionError(f"{self.path}: {self.key} {what} = {value!r}, expected a positive number")
        return float(value)


def _affine_kind(net, prefix):
    split = any(k.startswith(prefix) and k.endswith("affine.proj.weight") for k in net.tensors)
    classic = any(k.startswith(prefix) and k.endswith("affine.weight") for k in net.tensors)
    if split and classic:
        raise ConversionError(f"{net.path}: {net.key} mixes StyleSplit (affine.proj.weight) and classic "
                              "(affine.weight) affines")
    if not split and not classic:
        raise ConversionError(f"{net.path}: {net.key}.{prefix}*: no affine.proj.weight or affine.weight key "
                              "(expected a StyleGAN2 synthesis network)")
    return "stylesplit" if split else "classic"


def _synthesis_config(net, synthesis_path, top_kwargs):
    syn = pr.submodule(net.module, synthesis_path)
    if syn is None:
        raise ConversionError(f"{net.path}: {net.key}.{synthesis_path}: missing synthesis network")
    sk = pr.init_kwargs(syn)
    prefix = synthesis_path + "."
    cfg = {}
    cfg["w_dim"] = net.int_value(_first(sk.get("w_dim"), _attr(syn, "w_dim"), top_kwargs.get("w_dim"), 512),
                                 "w_dim")
    cfg["img_resolution"] = net.int_value(_first(sk.get("img_resolution"), _attr(syn, "img_resolution"),
                                                       top_kwargs.get("img_resolution")), "img_resolution")
    cfg["img_channels"] = net.int_value(_first(sk.get("img_channels"), _attr(syn, "img_channels"),
                                                     top_kwargs.get("img_channels")), "img_channels")
    if cfg["img_resolution"] is None or cfg["img_channels"] is None:
        raise ConversionError(f"{net.path}: {net.key}.{synthesis_path}: img_resolution/img_channels not found in "
                              "_init_kwargs or attributes")
    r = cfg["img_resolution"]
    if r < 4 or r & (r - 1):
        raise ConversionError(f"{net.path}: {net.key} img_resolution = {r}, expected a power of two >= 4")
    cfg["channel_base"] = net.int_value(_first(sk.get("channel_base"), top_kwargs.get("channel_base"), 32768),
                                        "channel_base")
    cfg["channel_max"] = net.int_value(_first(sk.get("channel_max"), top_kwargs.get("channel_max"), 512),
                                       "channel_max")
    arch = _first(sk.get("architecture"), top_kwargs.get("architecture"), "skip")
    if arch != "skip":
        raise ConversionError(f"{net.path}: {net.key} synthesis architecture = {arch!r}, only 'skip' is supported")
    cfg["affine"] = _affine_kind(net, prefix)
    return cfg


def read_guide_config(net):
    gk = pr.init_kwargs(net.module)
    mapping = pr.submodule(net.module, "backbone.mapping")
    if mapping is None:
        raise ConversionError(f"{net.path}: {net.key}.backbone.mapping: missing mapping network")
    mk = pr.init_kwargs(mapping)
    c_dim = _first(mk.get("c_dim"), _attr(mapping, "c_dim"), gk.get("c_dim"), 0)
    if c_dim not in (0, None):
        raise ConversionError(f"{net.path}: {net.key} c_dim = {c_dim!r}, expected 0 (Perm is unconditional)")
    syn = _synthesis_config(net, "backbone.synthesis", gk)
    n_fc = sum(1 for k in net.tensors if k.startswith("backbone.mapping.fc") and k.endswith(".weight"))
    layers = net.int_value(_first(mk.get("num_layers"), _attr(mapping, "num_layers"),
                                        _get(gk, "mapping_kwargs", "num_layers"), n_fc or None), "mapping num_layers")
    if layers is None:
        raise ConversionError(f"{net.path}: {net.key}.backbone.mapping: no fc layers")
    fc0 = pr.submodule(net.module, "backbone.mapping.fc0")
    lr_mul = net.float_value(_first(mk.get("lr_multiplier"), _get(gk, "mapping_kwargs", "lr_multiplier"),
                                    pr.init_kwargs(fc0).get("lr_multiplier") if fc0 is not None else None,
                                    _attr(fc0, "bias_gain"), 0.01), "mapping lr_multiplier")
    z_dim = net.int_value(_first(mk.get("z_dim"), _attr(mapping, "z_dim"), gk.get("z_dim"), 512), "z_dim")
    cfg = {"z_dim": z_dim, "w_dim": syn["w_dim"], "mapping_layers": layers, "mapping_lr_mul": lr_mul,
           "img_resolution": syn["img_resolution"], "img_channels": syn["img_channels"],
           "channel_base": syn["channel_base"], "channel_max": syn["channel_max"], "affine": syn["affine"],
           "decoder_hidden": int(net.shape("decoder.net.0.weight")[0])}
    w_dim_map = _first(mk.get("w_dim"), _attr(mapping, "w_dim"))
    if w_dim_map is not None and w_dim_map != cfg["w_dim"]:
        raise ConversionError(f"{net.path}: {net.key} mapping w_dim {w_dim_map} != synthesis w_dim {cfg['w_dim']}")
    return cfg


def read_superres_config(net):
    gk = pr.init_kwargs(net.module)
    mode = _first(gk.get("sr_mode"), _attr(net.module, "sr_mode"), "hybrid")
    if mode != "hybrid":
        raise ConversionError(f"{net.path}: {net.key} sr_mode = {mode!r}, only 'hybrid' is supported")
    in_shape = net.shape("backbone.inc.double_conv.0.weight")
    out_shape = net.shape("backbone.outc.conv.weight")
    if len(in_shape) != 4 or len(out_shape) != 4:
        raise ConversionError(f"{net.where('backbone.inc.double_conv.0.weight')}: expected 4-D conv weights")
    guide_channels = net.int_value(_first(gk.get("img_channels"), _attr(net.module, "img_channels"),
                                                int(in_shape[1]) - 1), "img_channels")
    knn = int(out_shape[0]) - guide_channels
    if knn <= 0:
        raise ConversionError(f"{net.where('backbone.outc.conv.weight')}: {out_shape[0]} output channels, expected "
                              f"more than the {guide_channels} guide channels (blend weights + correction)")
    resolution = net.int_value(_first(gk.get("img_resolution"), _attr(net.module, "img_resolution")),
                               "img_resolution")
    if resolution is None:
        n = int(np.prod(net.shape("knn_index"))) // knn
        resolution = int(round(math.sqrt(n)))
    guide_resolution = net.int_value(_first(gk.get("raw_resolution"), _attr(net.module, "raw_resolution"),
                                                  32), "raw_resolution")
    return {"guide_channels": guide_channels, "guide_resolution": guide_resolution, "resolution": resolution,
            "knn": knn, "base_channels": int(in_shape[0])}


def read_residual_config(net):
    gk = pr.init_kwargs(net.module)
    syn = _synthesis_config(net, "backbone", gk)
    cfg = {"z_dim": net.int_value(_first(gk.get("z_dim"), 512), "z_dim"), "w_dim": syn["w_dim"],
           "mapping_layers": 0, "mapping_lr_mul": 0.01, "img_resolution": syn["img_resolution"],
           "img_channels": syn["img_channels"], "channel_base": syn["channel_base"],
           "channel_max": syn["channel_max"], "affine": syn["affine"],
           "decoder_hidden": int(net.shape("decoder.net.0.weight")[0])}
    encoder = pr.submodule(net.module, "encoder")
    if encoder is None:
        raise ConversionError(f"{net.path}: {net.key}.encoder: missing VAE encoder")
    ek = pr.init_kwargs(encoder)
    space = _first(ek.get("space"), gk.get("encode_space"), gk.get("space"), "w")
    if space != "w":
        raise ConversionError(f"{net.path}: {net.key} encoder space = {space!r}, only 'w' is supported")
    embed = net.shape("encoder.embed.0.weight")
    channels = []
    while f"encoder.conv{len(channels)}.conv.1.weight" in net.tensors:
        channels.append(int(net.shape(f"encoder.conv{len(channels)}.conv.1.weight")[0]))
    if not channels:
        raise ConversionError(f"{net.where('encoder.conv0.conv.1.weight')}: missing (no encoder blocks)")
    fc = net.shape("encoder.fc.weight")
    pool = int(round(math.sqrt(fc[1] / channels[-1])))
    if pool * pool * channels[-1] != fc[1]:
        raise ConversionError(f"{net.where('encoder.fc.weight')}: shape {list(fc)} does not match "
                              f"{channels[-1]} channels pooled to a square")
    se = net.shape("encoder.conv0.conv.5.fc1.weight")
    if se[0] <= 0 or channels[0] % se[0]:
        raise ConversionError(f"{net.where('encoder.conv0.conv.5.fc1.weight')}: shape {list(se)} is not "
                              f"{channels[0]}/reduction")
    fc_mod = pr.submodule(net.module, "encoder.fc")
    fc_lr = net.float_value(_first(pr.init_kwargs(fc_mod).get("lr_multiplier") if fc_mod is not None else None,
                                   _attr(fc_mod, "bias_gain"), 0.01), "encoder fc lr_multiplier")
    enc = {"in_channels": int(embed[1]), "embed_channels": int(embed[0]), "channels": channels, "pool": pool,
           "w_dim": int(fc[0]) // 2, "se_reduction": channels[0] // int(se[0]), "fc_lr_mul": fc_lr}
    return cfg, enc


# ---- validation against the expected state dicts ---------------------------------------------------------

def _check(net, spec):
    """Every expected key present with its shape and kind. Returns the keys the pickle has beyond `spec`."""
    for name, (shape, kind) in spec.items():
        t = net.tensors.get(name)
        if t is None:
            raise ConversionError(f"{net.where(name)}: missing (expected shape {list(shape)})")
        if tuple(t.shape) != tuple(shape):
            raise ConversionError(f"{net.where(name)}: shape {list(t.shape)}, expected {list(shape)}")
        k = t.dtype.kind
        if kind == FLOAT and k != "f":
            raise ConversionError(f"{net.where(name)}: dtype {t.dtype}, expected a floating-point tensor")
        if kind == INDEX and k not in "iu":
            raise ConversionError(f"{net.where(name)}: dtype {t.dtype}, expected an integer index tensor")
        if kind == COUNT and k not in "iuf":
            raise ConversionError(f"{net.where(name)}: dtype {t.dtype}, expected a number")
        if kind == FLOAT and not np.isfinite(t).all():
            raise ConversionError(f"{net.where(name)}: holds NaN or infinite values")
    return [k for k in net.tensors if k not in spec]


# ---- the frame conversion --------------------------------------------------------------------------------

def _official_to_ours():
    """(R (3, 3) float64, scale) of the official frame (cm, +Y up, face +Z) -> ours (m, +Z up, face -Y)."""
    from . import _perm
    R, scale = _perm.frame_transform("perm", "blender")
    return np.asarray(R, np.float64), float(scale)


def rotate_features(f):
    """Official -> our axes on codec features [..., 50, 6] (Re x,y,z | Im x,y,z): (x, y, z) -> (x, -z, y)."""
    R, _ = _official_to_ours()
    f = np.asarray(f)
    out = np.empty_like(f)
    for base in (0, 3):
        out[..., base:base + 3] = (f[..., base:base + 3].astype(np.float64) @ R.T).astype(f.dtype)
    return out


def official_to_ours_point(p):
    """Official point (cm, +Y up, face +Z) -> ours (m, +Z up, face -Y)."""
    R, scale = _official_to_ours()
    q = (R @ np.asarray([float(v) for v in p], np.float64)) * scale
    return [round(float(v), 12) + 0.0 for v in q]  # + 0.0: no -0.0


def _f32(a):
    return np.asarray(a, dtype=np.float32, order="C")  # keeps 0-d scalars 0-d


def _convert_codec(out, prefix, net, frame):
    mean = _f32(net.tensors["strand_codec.mean_shape"])
    basis = _f32(net.tensors["strand_codec.blend_shapes"])
    if frame == "blender":
        mean = rotate_features(mean) / np.float32(100.0)
        basis = rotate_features(basis)
    out[prefix + "strand_codec.mean_shape"] = _f32(mean)
    out[prefix + "strand_codec.blend_shapes"] = _f32(basis)


def _orthonormality_error(basis):
    b = np.asarray(basis, dtype=np.float64).reshape(basis.shape[0], -1)
    return float(np.abs(b @ b.T - np.eye(b.shape[0])).max())


# ---- writing the model file ------------------------------------------------------------------------------

_ST_DTYPES = {np.dtype("<f4"): "F32", np.dtype("<i8"): "I64"}


def write_safetensors(path, tensors, metadata, force=False):
    """Write name -> array (float32 / int64) + metadata (str -> str) as safetensors, atomically.

    Names in sorted order; header padded with spaces to a multiple of 8. Streams the arrays (no full copy).
    Without `force` an existing `path` is never replaced (FileExistsError).
    """
    path = os.fspath(path)
    header = {}
    offset = 0
    names = sorted(tensors)
    arrays = []
    for name in names:
        a = np.asarray(tensors[name], order="C")
        dt = _ST_DTYPES.get(a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype)
        if dt is None:
            raise TypeError(f"{path}: tensor {name!r} has dtype {a.dtype}, expected float32 or int64")
        a = a.astype(a.dtype.newbyteorder("<"), copy=False)
        header[name] = {"dtype": dt, "shape": list(a.shape), "data_offsets": [offset, offset + a.nbytes]}
        offset += a.nbytes
        arrays.append(a)
    if metadata:
        for k, v in metadata.items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise TypeError(f"{path}: metadata {k!r} must map str -> str")
        header["__metadata__"] = dict(metadata)
    text = json.dumps(header, separators=(",", ":"), sort_keys=False).encode("utf-8")
    text += b" " * (-len(text) % 8)
    folder = os.path.dirname(os.path.abspath(path))
    if not force and os.path.exists(path):
        raise FileExistsError(f"{path}: exists; pass force=True (--force) to replace it")
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp", dir=folder)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # mkstemp's 0600 would make the model private to its converter
        with os.fdopen(fd, "wb") as f:
            f.write(len(text).to_bytes(8, "little"))
            f.write(text)
            for a in arrays:
                f.write(memoryview(a.reshape(-1)).cast("B"))
            f.flush()
            os.fsync(f.fileno())
        if force:
            os.replace(tmp, path)
        else:
            try:
                os.link(tmp, path)  # fails if path appeared meanwhile: never overwrite
            except FileExistsError:
                raise FileExistsError(f"{path}: exists; pass force=True (--force) to replace it") from None
            except OSError:
                if os.path.exists(path):
                    raise FileExistsError(f"{path}: exists; pass force=True (--force) to replace it") from None
                os.replace(tmp, path)
            if os.path.exists(tmp):
                os.unlink(tmp)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


# ---- the conversion --------------------------------------------------------------------------------------

def _resolve_sources(src):
    if isinstance(src, (str, os.PathLike)):
        folder = os.fspath(src)
        if not os.path.isdir(folder):
            raise FileNotFoundError(f"{folder}: not a directory (expected the folder holding {GUIDE_FILE}, "
                                    f"{SUPERRES_FILE} and {RESIDUAL_FILE})")
        paths = [os.path.join(folder, name) for _, name, _ in NETWORKS]
    else:
        paths = [os.fspath(p) for p in src]
        if len(paths) != 3:
            raise ValueError(f"convert: expected a folder or 3 pickle paths ({GUIDE_FILE}, {SUPERRES_FILE}, "
                             f"{RESIDUAL_FILE}), got {len(paths)}")
    for p in paths:
        if not os.path.isfile(p):
            raise FileNotFoundError(f"{p}: no such checkpoint file")
    return paths


def _sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _load_network(prefix, path, key, report):
    top = pr.load_pickle(path)
    if not isinstance(top, dict):
        raise ConversionError(f"{path}: top level is a {pr.class_name(top)}, expected the dict of a network "
                              f"pickle (training_set_kwargs, G, D, G_ema, augment_pipe)")
    if key not in top:
        raise ConversionError(f"{path}: no key {key!r} (has {sorted(map(str, top))}); is this the right pickle?")
    if top[key] is None:
        raise ConversionError(f"{path}: {key} is None")
    for k, v in top.items():
        if k != key:
            what = "None" if v is None else pr.class_name(v)
            report["dropped"].append(f"{os.path.basename(path)}: {k} ({what})")
    net = _Network(prefix, path, key, top[key])
    for name in net.non_persistent:
        report["dropped"].append(f"{os.path.basename(path)}: {key}.{name} (non-persistent buffer)")
    return net, top


def _scalp_from(top, frame):
    tsk = pr._plain(top.get("training_set_kwargs")) if isinstance(top, dict) else None
    bounds = list(OFFICIAL_SCALP_BOUNDS)
    centroid = list(OFFICIAL_CENTROID_CM)
    if isinstance(tsk, dict):
        b = tsk.get("scalp_bounds")
        if isinstance(b, (list, tuple)) and len(b) == 4 and all(isinstance(v, (int, float)) for v in b):
            bounds = [float(v) for v in b]
        c = tsk.get("centroid")
        if isinstance(c, (list, tuple)) and len(c) == 3 and all(isinstance(v, (int, float)) for v in c):
            centroid = [float(v) for v in c]
    if frame == "blender":
        centroid = official_to_ours_point(centroid)
    return {"centroid": centroid, "bounds": bounds}


def convert(src, out_path, frame="blender", force=False):
    """Convert the official checkpoints to our model file.

    src: a folder holding the three pickles, or three paths (raw-texture, super-res, VAE), in that order.
    out_path: the .safetensors to write (never replaced unless `force`). frame: "blender" (ours: m, +Z up,
    face -Y) or "perm" (official: cm, +Y up, face +Z; no conversion). Returns a report dict: out, frame,
    config (name "paper" or "custom"), tensors (count), parameters (trainable counts per network), sources
    (file -> sha256), dropped (what was not written, and why), warnings.
    Raises ConversionError / PickleFormatError naming the file and key, FileExistsError, FileNotFoundError.
    """
    if frame not in ("blender", "perm"):
        raise ValueError(f"convert: frame = {frame!r}, expected 'blender' or 'perm'")
    out_path = os.fspath(out_path)
    if not force and os.path.exists(out_path):
        raise FileExistsError(f"{out_path}: exists; pass force=True (--force) to replace it")
    paths = _resolve_sources(src)
    report = {"out": out_path, "frame": frame, "sources": {}, "dropped": [], "warnings": [], "parameters": {}}
    out = {}
    nets = {}

    # guide generator
    guide, top_guide = _load_network("guide", paths[0], "G_ema", report)
    gcfg = read_guide_config(guide)
    guide_k = gcfg["img_channels"]
    extra = _check(guide, guide_spec(gcfg, guide_k))
    nets["guide"] = (guide, extra)
    scalp = _scalp_from(top_guide, frame)
    del top_guide

    # super-resolution U-Net
    sup, _ = _load_network("superres", paths[1], "G", report)
    scfg = read_superres_config(sup)
    if scfg["guide_channels"] != guide_k:
        raise ConversionError(f"{sup.path}: G has {scfg['guide_channels']} guide channels, the guide generator "
                              f"({guide.file}) makes {guide_k}")
    if scfg["guide_resolution"] != gcfg["img_resolution"]:
        raise ConversionError(f"{sup.path}: G raw_resolution = {scfg['guide_resolution']}, the guide generator "
                              f"({guide.file}) makes {gcfg['img_resolution']}²")
    extra = _check(sup, superres_spec(scfg, scfg["guide_channels"]))
    knn = sup.tensors["knn_index"]
    g2 = scfg["guide_resolution"] ** 2
    if knn.size and (int(knn.min()) < 0 or int(knn.max()) >= g2):
        raise ConversionError(f"{sup.where('knn_index')}: entries in [{int(knn.min())}, {int(knn.max())}], "
                              f"expected guide texel indices in [0, {g2})")
    nets["superres"] = (sup, extra)

    # residual VAE
    res, _ = _load_network("residual", paths[2], "G", report)
    rcfg, ecfg = read_residual_config(res)
    res_k = int(res.shape("strand_codec.blend_shapes")[0])
    if res_k != guide_k + rcfg["img_channels"]:
        raise ConversionError(f"{res.where('strand_codec.blend_shapes')}: {res_k} blend shapes, expected "
                              f"{guide_k} guide + {rcfg['img_channels']} residual coefficients")
    if ecfg["in_channels"] != rcfg["img_channels"] + 1:
        raise ConversionError(f"{res.where('encoder.embed.0.weight')}: {ecfg['in_channels']} input channels, "
                              f"expected {rcfg['img_channels']} residual + 1 mask")
    if ecfg["w_dim"] != rcfg["w_dim"]:
        raise ConversionError(f"{res.where('encoder.fc.weight')}: encodes w_dim {ecfg['w_dim']}, the synthesis "
                              f"takes {rcfg['w_dim']}")
    extra = _check(res, residual_spec(rcfg, ecfg, res_k))
    nets["residual"] = (res, extra)

    # codecs: each network carries its own copy; they should be the first rows of one basis
    ref = _f32(res.tensors["strand_codec.blend_shapes"])
    ref_mean = _f32(res.tensors["strand_codec.mean_shape"])
    for name in ("guide", "superres"):
        net = nets[name][0]
        b = _f32(net.tensors["strand_codec.blend_shapes"])
        m = _f32(net.tensors["strand_codec.mean_shape"])
        d = max(float(np.abs(b - ref[: b.shape[0]]).max()), float(np.abs(m - ref_mean).max()))
        if d > 1e-5:
            report["warnings"].append(f"{net.file}: strand codec differs from {res.file}'s first {b.shape[0]} rows "
                                      f"(max |diff| {d:.3g}); each network keeps its own")
    for name, (net, _) in nets.items():
        err = _orthonormality_error(net.tensors["strand_codec.blend_shapes"])
        if err > 1e-3:
            report["warnings"].append(f"{net.file}: strand_codec.blend_shapes rows not orthonormal (max |BBᵀ-I| "
                                      f"{err:.3g}); the frame conversion assumes an orthonormal basis")

    # tensors, under prefix + official name, with the frame conversion
    s = np.float32(0.01)
    for name, (net, extra) in nets.items():
        for k in extra:
            report["dropped"].append(f"{net.file}: {net.key}.{k} (not part of the converted architecture)")
        report["parameters"][name] = int(sum(net.tensors[k].size for k in net.params if k not in extra))
        p = name + "."
        for k, t in net.tensors.items():
            if k in extra or k.startswith("strand_codec."):
                continue
            if k == "knn_index":
                out[p + k] = np.asarray(t, dtype=np.int64, order="C")
            else:
                out[p + k] = _f32(t)
        _convert_codec(out, p, net, frame)
    if frame == "blender":
        g = guide_k
        w = out["guide.decoder.net.2.weight"].copy()
        b = out["guide.decoder.net.2.bias"].copy()
        w[1:g + 1] *= s
        b[1:g + 1] *= s
        out["guide.decoder.net.2.weight"], out["guide.decoder.net.2.bias"] = w, b
        w = out["superres.backbone.inc.double_conv.0.weight"].copy()
        w[:, 0:g] *= np.float32(100.0)
        out["superres.backbone.inc.double_conv.0.weight"] = w
        kn = scfg["knn"]
        w = out["superres.backbone.outc.conv.weight"].copy()
        b = out["superres.backbone.outc.conv.bias"].copy()
        w[kn:kn + g] *= s
        b[kn:kn + g] *= s
        out["superres.backbone.outc.conv.weight"], out["superres.backbone.outc.conv.bias"] = w, b
        out["residual.mean"] = out["residual.mean"] * s
        out["residual.std"] = out["residual.std"] * s

    config = {"name": "custom", "guide": gcfg, "superres": scfg, "residual": rcfg, "encoder": ecfg,
              "scalp": scalp, "truncation_cutoff": -1}
    if all(config[k] == PAPER_CONFIG[k] for k in PAPER_CONFIG):
        config["name"] = "paper"
        for name, n in report["parameters"].items():
            if n != PAPER_PARAMETER_COUNTS[name]:
                report["warnings"].append(f"{name}: {n} trainable parameters, the paper has "
                                          f"{PAPER_PARAMETER_COUNTS[name]}")
    for path in paths:
        report["sources"][os.path.basename(path)] = _sha256(path)
    metadata = {
        "format": "perm-model",
        "version": "1",
        "frame": frame,
        "units": "m" if frame == "blender" else "cm",
        "licence": LICENCE,
        "source": "converted from official Perm checkpoints: " + ", ".join(
            f"{name} sha256 {digest}" for name, digest in report["sources"].items()),
        "metrics": "{}",
        "config": json.dumps(config, sort_keys=False),
    }
    write_safetensors(out_path, out, metadata, force=force)
    report["config"] = config
    report["tensors"] = len(out)
    return report


def main(argv=None):
    ap = argparse.ArgumentParser(
        prog="python3 -m perm.convert",
        description="Convert the official Perm checkpoints (three network pickles) to a Perm Hair model file. "
                    "Needs no torch; nothing from the pickles is executed.")
    ap.add_argument("paths", nargs="+", metavar="SRC",
                    help=f"SRC_DIR OUT, or {GUIDE_FILE} {SUPERRES_FILE} {RESIDUAL_FILE} OUT")
    ap.add_argument("--frame", choices=("blender", "perm"), default="blender",
                    help="blender: ours (m, +Z up, face -Y; default); perm: keep the official frame (cm, debugging)")
    ap.add_argument("--force", action="store_true", help="replace OUT if it exists")
    ap.add_argument("--json", action="store_true", help="print the full report as JSON")
    args = ap.parse_args(argv)
    if len(args.paths) not in (2, 4):
        ap.error("expected SRC_DIR OUT or three pickle paths then OUT")
    src = args.paths[0] if len(args.paths) == 2 else args.paths[:3]
    try:
        report = convert(src, args.paths[-1], frame=args.frame, force=args.force)
    except (ValueError, OSError, TypeError) as e:
        print(f"perm.convert: error: {e}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        cfg = report["config"]
        print(f"wrote {report['out']}: {report['tensors']} tensors, configuration {cfg['name']!r}, "
              f"frame {report['frame']}")
        for name, n in report["parameters"].items():
            print(f"  {name}: {n:,} trainable parameters")
        print(f"  dropped: {len(report['dropped'])} item(s)")
        for d in report["dropped"]:
            print(f"    {d}")
        for w in report["warnings"]:
            print(f"  warning: {w}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
