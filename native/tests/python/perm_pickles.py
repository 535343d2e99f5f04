"""Test fixture: network pickles with the structure of the official Perm checkpoints, written without torch.

What the official files look like (PERM_REFERENCE §3.7, §4.8): a plain pickle of a dict
{training_set_kwargs, G, D, G_ema, augment_pipe}; every Perm/StyleGAN class instance pickles as
``torch_utils.persistence._reconstruct_persistent_obj(meta)`` (meta: type, version, module_src, class_name,
state = the module __dict__); torch.nn built-ins, ``models.strand_codec.StrandCodec`` and
``dnnlib.util.EasyDict`` pickle by reference (NEWOBJ + BUILD / SETITEMS); tensors as
``torch._utils._rebuild_tensor_v2(storage, offset, size, stride, requires_grad, hooks)``, parameters wrapped in
``torch._utils._rebuild_parameter``, storages as ``torch.storage._load_from_bytes(<legacy torch.save blob>)``.

The writer emits those globals by name through a pure-Python pickler, so neither torch nor the official code
is needed. The expected state dicts are written out here from the reference tables, independently of the
converter's own.
"""
from __future__ import annotations

import collections
import copyreg
import io
import pickle
import struct
import zipfile

import numpy as np

MAGIC = 0x1950A86A20F9469CFC6C
STORAGE_NAMES = {np.dtype("<f4"): "FloatStorage", np.dtype("<f8"): "DoubleStorage", np.dtype("<f2"): "HalfStorage",
                 np.dtype("<i8"): "LongStorage", np.dtype("<i4"): "IntStorage", np.dtype("u1"): "ByteStorage"}

# ---- the pickling machinery ------------------------------------------------------------------------------


class GlobalRef:
    """A name pickled as a global (module, qualname), never resolved here."""

    def __init__(self, module, name):
        self.module, self.name = module, name

    def __call__(self, *args):  # pickle wants reduce functions to be callable
        raise RuntimeError("stand-in only")


class Reduced:
    """Pickles as func(*args) [+ BUILD state]."""

    def __init__(self, func, args, state=None):
        self.func, self.args, self.state = func, args, state

    def __reduce_ex__(self, proto):
        return (self.func, self.args) if self.state is None else (self.func, self.args, self.state)


class NewObj:
    """Pickles as cls.__new__(cls) (NEWOBJ) + BUILD state + SETITEMS items, like a plain Python class."""

    def __init__(self, cls_ref, state=None, items=None):
        self.cls_ref, self.state, self.items = cls_ref, state, items

    @property
    def __class__(self):  # pickle checks that args[0] of __newobj__ is the object's class
        return self.cls_ref

    def __reduce_ex__(self, proto):
        return (copyreg.__newobj__, (self.cls_ref,), self.state, None,
                iter(self.items.items()) if self.items else None)


class _Pickler(pickle._Pickler):
    """Pure-Python pickler that writes GlobalRef as a global without importing it."""

    def __init__(self, f, protocol, storage_id=None):
        super().__init__(f, protocol=protocol)
        self._storage_id = storage_id

    def persistent_id(self, obj):
        return self._storage_id(obj) if self._storage_id else None

    def save(self, obj, save_persistent_id=True):
        if type(obj) is GlobalRef:
            if self.proto >= 4:
                self.save(obj.module)
                self.save(obj.name)
                self.write(pickle.STACK_GLOBAL)
            else:
                self.write(pickle.GLOBAL + obj.module.encode() + b"\n" + obj.name.encode() + b"\n")
            return
        super().save(obj, save_persistent_id)


def dumps(obj, protocol=4, storage_id=None):
    buf = io.BytesIO()
    _Pickler(buf, protocol, storage_id).dump(obj)
    return buf.getvalue()


class _StorageMark:
    pass


def legacy_blob(flat, key="94371024"):
    """torch.save(storage, _use_new_zipfile_serialization=False) of the 1-D array `flat`."""
    flat = np.ascontiguousarray(flat).reshape(-1)
    stype = GlobalRef("torch", STORAGE_NAMES[flat.dtype])
    mark = _StorageMark()
    out = io.BytesIO()
    for header in (MAGIC, 1001, {"protocol_version": 1001, "little_endian": True,
                                 "type_sizes": {"short": 2, "int": 4, "long": 4}}):
        out.write(dumps(header, protocol=2))
    out.write(dumps(mark, 2, lambda o: ("storage", stype, key, "cpu", flat.size, None) if o is mark else None))
    out.write(dumps([key], protocol=2))
    out.write(struct.pack("<q", flat.size))
    out.write(flat.tobytes())
    return out.getvalue()


def zip_blob(flat, key="0"):
    """The newer zip serialisation of a storage (what _load_from_bytes also accepts)."""
    flat = np.ascontiguousarray(flat).reshape(-1)
    stype = GlobalRef("torch", STORAGE_NAMES[flat.dtype])
    mark = _StorageMark()
    data = dumps(mark, 2, lambda o: ("storage", stype, key, "cpu", flat.size) if o is mark else None)
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as z:
        z.writestr("archive/data.pkl", data)
        z.writestr("archive/byteorder", "little")
        z.writestr(f"archive/data/{key}", flat.tobytes())
        z.writestr("archive/version", "3\n")
    return out.getvalue()


def storage(flat, fmt="legacy"):
    blob = legacy_blob(flat) if fmt == "legacy" else zip_blob(flat)
    return Reduced(GlobalRef("torch.storage", "_load_from_bytes"), (blob,))


def _strides(shape):
    s, acc = [], 1
    for n in reversed(shape):
        s.append(acc)
        acc *= n
    return tuple(reversed(s))


def tensor(arr, param=False, fmt="legacy"):
    arr = np.asarray(arr, order="C")
    t = Reduced(GlobalRef("torch._utils", "_rebuild_tensor_v2"),
                (storage(arr, fmt), 0, tuple(arr.shape), _strides(arr.shape), False, collections.OrderedDict()))
    if param:
        t = Reduced(GlobalRef("torch._utils", "_rebuild_parameter"), (t, True, collections.OrderedDict()))
    return t


def easydict(**items):
    return NewObj(GlobalRef("dnnlib.util", "EasyDict"), None, items)


# ---- module trees ----------------------------------------------------------------------------------------

MODULE_SRC = "# module source as pickled by torch_utils.persistence; never executed by the converter\n"


class Node:
    """A module: parameters, buffers, children and, for persistent classes, init kwargs."""

    def __init__(self, class_name="Module", kind="persistent", module="training.networks", init_kwargs=None,
                 attrs=None):
        self.class_name, self.kind, self.module = class_name, kind, module
        self.init_kwargs, self.attrs = init_kwargs, dict(attrs or {})
        self.params = collections.OrderedDict()
        self.buffers = collections.OrderedDict()
        self.non_persistent = set()
        self.children = collections.OrderedDict()

    def child(self, path):
        node = self
        for part in path.split("."):
            if part not in node.children:
                node.children[part] = Node()
            node = node.children[part]
        return node

    def to_pickle(self, fmt="legacy"):
        state = {"training": False,
                 "_parameters": collections.OrderedDict((k, tensor(v, True, fmt)) for k, v in self.params.items()),
                 "_buffers": collections.OrderedDict((k, tensor(v, False, fmt)) for k, v in self.buffers.items()),
                 "_non_persistent_buffers_set": set(self.non_persistent),
                 "_backward_hooks": collections.OrderedDict(), "_forward_hooks": collections.OrderedDict(),
                 "_forward_pre_hooks": collections.OrderedDict(), "_state_dict_hooks": collections.OrderedDict(),
                 "_load_state_dict_pre_hooks": collections.OrderedDict(),
                 "_modules": collections.OrderedDict((k, c.to_pickle(fmt)) for k, c in self.children.items())}
        state.update(self.attrs)
        if self.kind == "persistent":
            state["_init_args"] = ()
            state["_init_kwargs"] = easydict(**(self.init_kwargs or {}))
            meta = {"type": "class", "version": 6, "module_src": MODULE_SRC + f"class {self.class_name}: ...\n",
                    "class_name": self.class_name, "state": state}
            return Reduced(GlobalRef("torch_utils.persistence", "_reconstruct_persistent_obj"), (meta,))
        return NewObj(GlobalRef(self.module, self.class_name), state)


def build_tree(tensors, params, classify, empty=()):
    """Nested Nodes from flat dotted names. classify(path, node) sets class/kind; `empty` adds param-less modules."""
    root = Node()
    for name, value in tensors.items():
        path, _, leaf = name.rpartition(".")
        node = root.child(path) if path else root
        (node.params if name in params else node.buffers)[leaf] = value
    for path in empty:
        root.child(path)

    def visit(path, node):
        classify(path, node)
        for k, c in node.children.items():
            visit(f"{path}.{k}" if path else k, c)

    visit("", root)
    return root


def classify_default(path, node):
    last = path.rpartition(".")[2]
    if node.children and all(k.isdigit() for k in node.children):
        node.kind, node.module, node.class_name = "builtin", "torch.nn.modules.container", "Sequential"
    elif last == "strand_codec":
        node.kind, node.module, node.class_name = "builtin", "models.strand_codec", "StrandCodec"
    elif last.isdigit() or last in ("fc1", "fc2", "up", "avg_pool", "relu", "sigmoid"):
        w = node.params.get("weight")
        if "running_mean" in node.buffers:
            cls = ("torch.nn.modules.batchnorm", "BatchNorm2d")
        elif w is not None and w.ndim == 4:
            cls = ("torch.nn.modules.conv", "Conv2d")
        elif w is not None and w.ndim == 1:
            cls = ("torch.nn.modules.activation", "PReLU")
        elif w is not None and w.ndim == 2:  # StyleGAN FullyConnectedLayer: persistent
            node.class_name = "FullyConnectedLayer"
            node.attrs.update(bias_gain=1.0, weight_gain=float(1 / np.sqrt(w.shape[1])))
            return
        else:
            cls = ("torch.nn.modules.activation", "ReLU")
        node.kind, (node.module, node.class_name) = "builtin", cls
    else:
        node.class_name = {"": "Network", "mapping": "MappingNetwork", "synthesis": "SynthesisNetwork",
                           "decoder": "PCADecoder", "encoder": "EncodingNetwork"}.get(last, "Module")


# ---- expected state dicts from the reference tables (PERM_REFERENCE §4.2, §4.4, §4.5) ------------------

SMALL_GUIDE = {"z_dim": 32, "w_dim": 32, "mapping_layers": 2, "mapping_lr_mul": 0.01, "img_resolution": 8,
               "img_channels": 10, "channel_base": 128, "channel_max": 16, "affine": "stylesplit",
               "decoder_hidden": 8}
SMALL_SUPERRES = {"guide_channels": 10, "guide_resolution": 8, "resolution": 16, "knn": 4, "base_channels": 4}
SMALL_RESIDUAL = {"z_dim": 32, "w_dim": 32, "mapping_layers": 0, "mapping_lr_mul": 0.01, "img_resolution": 16,
                  "img_channels": 54, "channel_base": 128, "channel_max": 16, "affine": "stylesplit",
                  "decoder_hidden": 8}
SMALL_ENCODER = {"in_channels": 55, "embed_channels": 8, "channels": [8, 16], "pool": 2, "w_dim": 32,
                 "se_reduction": 4, "fc_lr_mul": 0.01}

PAPER_GUIDE = dict(SMALL_GUIDE, z_dim=512, w_dim=512, mapping_layers=4, img_resolution=32, channel_base=32768,
                   channel_max=512, decoder_hidden=64)
PAPER_SUPERRES = dict(SMALL_SUPERRES, guide_resolution=32, resolution=256, base_channels=64)
PAPER_RESIDUAL = dict(SMALL_RESIDUAL, z_dim=512, w_dim=512, img_resolution=256, channel_base=32768,
                      channel_max=512, decoder_hidden=64)
PAPER_ENCODER = dict(SMALL_ENCODER, embed_channels=64, channels=[128, 256, 512, 512], pool=4, w_dim=512,
                     se_reduction=16)


def _synthesis_shapes(cfg, prefix):
    """(name, shape, is_param) of a StyleGAN2 skip synthesis network (b4 ... bR)."""
    out = []
    C = lambda r: min(cfg["channel_base"] // r, cfg["channel_max"])  # noqa: E731
    aff = (lambda c: [("affine.proj.weight", (3 * c, cfg["w_dim"])), ("affine.proj.bias", (3 * c,))]) \
        if cfg["affine"] == "stylesplit" else (lambda c: [("affine.weight", (c, cfg["w_dim"])), ("affine.bias", (c,))])
    r = 4
    while r <= cfg["img_resolution"]:
        b = f"{prefix}b{r}."
        if r == 4:
            out.append((b + "const", (C(4), 4, 4), True))
        convs = [("conv1", C(r), C(r))] if r == 4 else [("conv0", C(r // 2), C(r)), ("conv1", C(r), C(r))]
        for name, cin, cout in convs:
            out += [(f"{b}{name}.{k}", s, True) for k, s in aff(cin)]
            out += [(f"{b}{name}.weight", (cout, cin, 3, 3), True), (f"{b}{name}.bias", (cout,), True),
                    (f"{b}{name}.noise_strength", (), True), (f"{b}{name}.resample_filter", (4, 4), False),
                    (f"{b}{name}.noise_const", (r, r), False)]
        out += [(f"{b}torgb.{k}", s, True) for k, s in aff(C(r))]
        out += [(f"{b}torgb.weight", (cfg["img_channels"], C(r), 1, 1), True),
                (f"{b}torgb.bias", (cfg["img_channels"],), True), (b + "resample_filter", (4, 4), False)]
        r *= 2
    return out


def _head_shapes(c, hidden):
    return [("decoder.net.0.weight", (hidden, c), True), ("decoder.net.0.bias", (hidden,), True),
            ("decoder.net.2.weight", (c + 1, hidden), True), ("decoder.net.2.bias", (c + 1,), True)]


def guide_shapes(cfg):
    out = []
    for i in range(cfg["mapping_layers"]):
        out += [(f"backbone.mapping.fc{i}.weight", (cfg["w_dim"], cfg["z_dim"] if i == 0 else cfg["w_dim"]), True),
                (f"backbone.mapping.fc{i}.bias", (cfg["w_dim"],), True)]
    out.append(("backbone.mapping.w_avg", (cfg["w_dim"],), False))
    out += _synthesis_shapes(cfg, "backbone.synthesis.")
    out += _head_shapes(cfg["img_channels"], cfg["decoder_hidden"])
    return out


def _bn_shapes(prefix, c):
    return [(prefix + "weight", (c,), True), (prefix + "bias", (c,), True), (prefix + "running_mean", (c,), False),
            (prefix + "running_var", (c,), False), (prefix + "num_batches_tracked", (), False)]


def _dc_shapes(prefix, cin, mid, cout):
    return ([(prefix + "double_conv.0.weight", (mid, cin, 3, 3), True)] + _bn_shapes(prefix + "double_conv.1.", mid)
            + [(prefix + "double_conv.3.weight", (cout, mid, 3, 3), True)] + _bn_shapes(prefix + "double_conv.4.", cout))


def superres_shapes(cfg):
    b, g = cfg["base_channels"], cfg["guide_channels"]
    out = _dc_shapes("backbone.inc.", g + 1, b, b)
    out += _dc_shapes("backbone.down1.maxpool_conv.1.", b, 2 * b, 2 * b)
    out += _dc_shapes("backbone.down2.maxpool_conv.1.", 2 * b, 4 * b, 4 * b)
    out += _dc_shapes("backbone.down3.maxpool_conv.1.", 4 * b, 8 * b, 8 * b)
    out += _dc_shapes("backbone.down4.maxpool_conv.1.", 8 * b, 8 * b, 8 * b)
    out += _dc_shapes("backbone.up1.conv.", 16 * b, 8 * b, 4 * b)
    out += _dc_shapes("backbone.up2.conv.", 8 * b, 4 * b, 2 * b)
    out += _dc_shapes("backbone.up3.conv.", 4 * b, 2 * b, b)
    out += _dc_shapes("backbone.up4.conv.", 2 * b, b, b)
    out += [("backbone.outc.conv.weight", (cfg["knn"] + g, b, 1, 1), True),
            ("backbone.outc.conv.bias", (cfg["knn"] + g,), True),
            ("knn_index", (cfg["resolution"] ** 2 * cfg["knn"],), False)]
    return out


def residual_shapes(cfg, enc):
    out = _synthesis_shapes(cfg, "backbone.")
    e, cin = "encoder.", enc["embed_channels"]
    out += [(e + "embed.0.weight", (cin, enc["in_channels"], 3, 3), True)] + _bn_shapes(e + "embed.1.", cin)
    out += [(e + "embed.2.weight", (cin,), True)]
    for i, c in enumerate(enc["channels"]):
        p = f"{e}conv{i}."
        if cin != c:
            out += [(p + "shortcut.0.weight", (c, cin, 1, 1), True)] + _bn_shapes(p + "shortcut.1.", c)
        out += _bn_shapes(p + "conv.0.", cin) + [(p + "conv.1.weight", (c, cin, 3, 3), True),
                                                 (p + "conv.2.weight", (c,), True),
                                                 (p + "conv.3.weight", (c, c, 3, 3), True)]
        r = c // enc["se_reduction"]
        out += _bn_shapes(p + "conv.4.", c) + [(p + "conv.5.fc1.weight", (r, c, 1, 1), True),
                                               (p + "conv.5.fc2.weight", (c, r, 1, 1), True)]
        cin = c
    out += [(e + "fc.weight", (2 * enc["w_dim"], cin * enc["pool"] ** 2), True),
            (e + "fc.bias", (2 * enc["w_dim"],), True), (e + "w_avg", (enc["w_dim"],), False)]
    out += _head_shapes(cfg["img_channels"], cfg["decoder_hidden"])
    out += [("mean", (1, cfg["img_channels"], 1, 1), False), ("std", (1, cfg["img_channels"], 1, 1), False)]
    return out


def codec_shapes(k):
    return [("strand_codec.mean_shape", (1, 50, 6), False), ("strand_codec.blend_shapes", (k, 50, 6), False)]


def parameter_count(shapes):
    return sum(int(np.prod(s)) for _, s, p in shapes if p)


# ---- values ----------------------------------------------------------------------------------------------

def orthonormal_basis(k, rng):
    """k orthonormal rows over the 300 codec features, Im of the DC bin zero (as in data)."""
    a = rng.standard_normal((300, k))
    a.reshape(50, 6, k)[0, 3:] = 0
    q, _ = np.linalg.qr(a)
    return q.T.reshape(k, 50, 6).astype(np.float32)


def fill(shapes, rng, knn_range=None):
    """name -> array for (name, shape, is_param) with plausible values; returns (tensors, parameter names)."""
    f141 = np.array([1, 3, 3, 1], np.float32)
    tensors, params = collections.OrderedDict(), set()
    for name, shape, is_param in shapes:
        leaf = name.rpartition(".")[2]
        if leaf == "num_batches_tracked":
            v = np.array(1234, dtype=np.int64)
        elif leaf == "knn_index":
            v = rng.integers(0, knn_range, size=shape, dtype=np.int64)
        elif leaf == "resample_filter":
            v = np.outer(f141, f141) / np.float32(64)
        elif leaf in ("running_var", "std"):
            v = rng.uniform(0.5, 2.0, size=shape).astype(np.float32)
        else:
            v = rng.standard_normal(shape).astype(np.float32)
        tensors[name] = np.asarray(v, dtype=np.int64 if v.dtype == np.int64 else np.float32)
        if is_param:
            params.add(name)
    return tensors, params


# ---- whole pickles ---------------------------------------------------------------------------------------

def _empty_superres():
    out = []
    for p in ["backbone.inc."] + [f"backbone.down{i}.maxpool_conv.1." for i in range(1, 5)] + \
             [f"backbone.up{i}.conv." for i in range(1, 5)]:
        out += [p + "double_conv.2", p + "double_conv.5"]
    out += [f"backbone.down{i}.maxpool_conv.0" for i in range(1, 5)] + [f"backbone.up{i}.up" for i in range(1, 5)]
    return out


def network_pickle(top: dict, protocol=4):
    return dumps(top, protocol)


def make_checkpoints(folder, guide=SMALL_GUIDE, superres=SMALL_SUPERRES, residual=SMALL_RESIDUAL,
                     encoder=SMALL_ENCODER, seed=0, fmt="legacy", mutate=None, guide_training_set_kwargs=None):
    """Write the three pickles into `folder`; returns {prefix: (tensors in official names, parameter names)}.

    mutate(prefix, tensors, params) may edit a network's tensors before pickling (for failure tests).
    """
    import os
    rng = np.random.default_rng(seed)
    basis64 = orthonormal_basis(guide["img_channels"] + residual["img_channels"], rng)
    mean = rng.standard_normal((1, 50, 6)).astype(np.float32) * 3
    mean[0, 0, 3:] = 0
    k = guide["img_channels"]
    codec = lambda n: collections.OrderedDict(  # noqa: E731
        [("strand_codec.mean_shape", mean.copy()), ("strand_codec.blend_shapes", basis64[:n].copy())])
    out = {}

    # guide: G_ema (what is converted), G (a different copy: must be dropped), D, augment_pipe
    g_t, g_p = fill(guide_shapes(guide), rng)
    g_t.update(codec(k))
    if mutate:
        mutate("guide", g_t, g_p)
    out["guide"] = (g_t, g_p)
    gk = dict(z_dim=guide["z_dim"], w_dim=guide["w_dim"], c_dim=0, img_resolution=guide["img_resolution"],
              img_channels=guide["img_channels"], channel_base=guide["channel_base"],
              channel_max=guide["channel_max"], num_fp16_res=0, conv_clamp=None,
              mapping_kwargs=easydict(num_layers=guide["mapping_layers"]))

    def classify_guide(path, node):
        classify_default(path, node)
        if path == "":
            node.class_name, node.init_kwargs = "RawNeuralTexture", gk
        elif path == "backbone":
            node.class_name, node.init_kwargs = "StyleGAN2Backbone", gk
        elif path == "backbone.mapping":
            node.init_kwargs = dict(z_dim=guide["z_dim"], c_dim=0, w_dim=guide["w_dim"], num_ws=0,
                                    num_layers=guide["mapping_layers"])
            node.attrs.update(z_dim=guide["z_dim"], c_dim=0, w_dim=guide["w_dim"], w_avg_beta=0.998)
        elif path == "backbone.synthesis":
            node.init_kwargs = dict(w_dim=guide["w_dim"], img_resolution=guide["img_resolution"],
                                    img_channels=guide["img_channels"], channel_base=guide["channel_base"],
                                    channel_max=guide["channel_max"], num_fp16_res=0)
            node.attrs.update(w_dim=guide["w_dim"], img_resolution=guide["img_resolution"])
        elif path.startswith("backbone.mapping.fc"):
            node.init_kwargs = dict(lr_multiplier=guide["mapping_lr_mul"], activation="lrelu")
            node.attrs.update(bias_gain=guide["mapping_lr_mul"])
        elif path.endswith(("conv0", "conv1")):
            node.class_name = "SynthesisLayer"

    g_tree = build_tree(g_t, g_p, classify_guide, empty=["decoder.net.1"])
    g_other = {n: v + np.float32(1) if v.dtype == np.float32 else v for n, v in g_t.items()}
    d_t = collections.OrderedDict([("b8.conv0.weight", rng.standard_normal((4, 11, 3, 3)).astype(np.float32)),
                                   ("b4.out.bias", np.zeros(1, np.float32))])
    tsk = dict(class_name="training.dataset.ImageFolderDataset", path="data/neural-textures",
               resolution=guide["img_resolution"], use_labels=False)
    tsk.update(guide_training_set_kwargs or {})
    top = {"training_set_kwargs": easydict(**tsk),
           "G": build_tree(g_other, g_p, classify_guide, empty=["decoder.net.1"]).to_pickle(fmt),
           "D": build_tree(d_t, set(d_t), classify_default).to_pickle(fmt),
           "G_ema": g_tree.to_pickle(fmt),
           "augment_pipe": None}
    with open(os.path.join(folder, "stylegan2-raw-texture.pkl"), "wb") as f:
        f.write(network_pickle(top))

    # super-resolution U-Net
    s_t, s_p = fill(superres_shapes(superres), rng, knn_range=superres["guide_resolution"] ** 2)
    s_t.update(codec(superres["guide_channels"]))
    if mutate:
        mutate("superres", s_t, s_p)
    out["superres"] = (s_t, s_p)

    def classify_superres(path, node):
        classify_default(path, node)
        if path == "":
            node.class_name = "NeuralTextureSuperRes"
            node.init_kwargs = dict(raw_resolution=superres["guide_resolution"],
                                    img_resolution=superres["resolution"], img_channels=superres["guide_channels"],
                                    sr_mode="hybrid")
        elif path == "backbone":
            node.class_name = "UNetModel"
            node.init_kwargs = dict(in_channels=superres["guide_channels"] + 1,
                                    out_channels=superres["guide_channels"] + superres["knn"], bilinear=True)
        elif path.endswith(".up"):
            node.kind, node.module, node.class_name = "builtin", "torch.nn.modules.upsampling", "Upsample"
        elif path.endswith("maxpool_conv.0"):
            node.kind, node.module, node.class_name = "builtin", "torch.nn.modules.pooling", "MaxPool2d"

    top = {"training_set_kwargs": easydict(resolution=superres["resolution"]),
           "G": build_tree(s_t, s_p, classify_superres, empty=_empty_superres()).to_pickle(fmt),
           "D": None, "G_ema": None, "augment_pipe": None}
    with open(os.path.join(folder, "unet-superres.pkl"), "wb") as f:
        f.write(network_pickle(top))

    # residual VAE
    r_t, r_p = fill(residual_shapes(residual, encoder), rng)
    r_t.update(codec(guide["img_channels"] + residual["img_channels"]))
    if mutate:
        mutate("residual", r_t, r_p)
    out["residual"] = (r_t, r_p)

    def classify_residual(path, node):
        classify_default(path, node)
        if path == "":
            node.class_name = "ResNeuralTexture"
            node.init_kwargs = dict(z_dim=residual["z_dim"], w_dim=residual["w_dim"],
                                    img_resolution=residual["img_resolution"], raw_channels=guide["img_channels"],
                                    img_channels=residual["img_channels"], img_scale=True,
                                    channel_base=residual["channel_base"], channel_max=residual["channel_max"],
                                    encoder_kwargs=easydict(num_layers=4, space="w"))
        elif path == "backbone":
            node.class_name = "SynthesisNetwork"
            node.init_kwargs = dict(w_dim=residual["w_dim"], img_resolution=residual["img_resolution"],
                                    img_channels=residual["img_channels"], channel_base=residual["channel_base"],
                                    channel_max=residual["channel_max"], num_fp16_res=0)
        elif path == "encoder":
            node.init_kwargs = dict(space="w", w_dim=encoder["w_dim"])
        elif path == "encoder.fc":
            node.init_kwargs = dict(lr_multiplier=encoder["fc_lr_mul"])
            node.attrs.update(bias_gain=encoder["fc_lr_mul"])
        elif path.startswith("encoder.conv") and path.count(".") == 1:
            node.class_name = "Bottleneck_IR_SE"
        elif path.endswith("conv.5"):
            node.kind, node.class_name = "persistent", "SEModule"

    empty = ["decoder.net.1"]
    for i, c in enumerate(encoder["channels"]):
        cin = encoder["embed_channels"] if i == 0 else encoder["channels"][i - 1]
        if cin == c:
            empty.append(f"encoder.conv{i}.shortcut.0")
        empty += [f"encoder.conv{i}.conv.5.avg_pool", f"encoder.conv{i}.conv.5.relu",
                  f"encoder.conv{i}.conv.5.sigmoid"]
    r_tree = build_tree(r_t, r_p, classify_residual, empty=empty)
    r_tree.buffers["scratch"] = np.zeros(3, np.float32)  # a non-persistent buffer: not in state_dict()
    r_tree.non_persistent.add("scratch")
    top = {"training_set_kwargs": easydict(resolution=residual["img_resolution"]), "G": r_tree.to_pickle(fmt),
           "D": None, "G_ema": None, "augment_pipe": None}
    with open(os.path.join(folder, "vae-res-texture.pkl"), "wb") as f:
        f.write(network_pickle(top))
    return out
