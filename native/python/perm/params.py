"""Perm parameter files: theta, beta, roots, seeds, truncation and the model's identity.

Two layouts:

* **Ours** (``.json``), the file ``perm generate --params`` / ``perm fit3d --params`` / ``perm fit-image
  --params`` write, extended compatibly. Keys: ``theta`` (flat floats) + ``theta_shape`` [theta_ws, w_dim]
  (W+), ``beta`` + ``beta_shape`` [beta_ws, w_dim] (W+), ``config`` (model configuration name), ``frame``
  ("blender": metres, +Z up, face toward -Y); optional ``roots`` (flat) + ``roots_shape`` [N, 3] (metres,
  our frame), ``theta_seed``, ``beta_seed``, ``root_seed``, ``seed``, ``truncation`` (psi; ``psi`` is read
  too), ``model`` (the model file's path, as the CLI writes it), ``model_id`` {config, sha256} (see
  model_identity), ``units`` ("m"), ``format`` ("perm-params"), ``version``. Other keys (errors, IoU...) are
  kept in ``Params.extra`` and written back.
* **Official** (``.npz``, the released code's ``projector.py`` output): ``theta`` [8, 512] W+, ``beta``
  [14, 512] W+, ``roots`` [N, 3] Cartesian **cm** in the official frame (+Y up, face +Z). Ours =
  (x_o, -z_o, y_o) / 100, so official = (100 x, 100 z, -100 y). The official random-sample layout
  (``gen_samples.py``: ``theta`` [512] a Z vector, ``beta`` [512] a W vector, no roots) is accepted too;
  ``wplus()`` maps its Z through the model and its roots must come from elsewhere (``Params.note`` says so).

Every reader validates: missing keys, wrong shapes, non-finite values, unknown frames or units raise
ValueError naming the file and the key. ``validate(p, model)`` checks shapes against a model (theta_ws x
w_dim, beta_ws x w_dim, z_dim).
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import zipfile
import zlib

import numpy as np

from . import _perm

__all__ = ["Params", "load", "save", "load_json", "save_json", "import_official", "export_official",
           "validate", "wplus", "official_from_ours", "ours_from_official", "model_identity", "from_model"]

FORMAT = "perm-params"
VERSION = 1
# Keys ours.json gives a meaning to; everything else is kept in Params.extra.
_KNOWN = {"theta", "theta_shape", "beta", "beta_shape", "config", "frame", "roots", "roots_shape", "theta_seed",
          "beta_seed", "root_seed", "seed", "truncation", "psi", "model", "model_id", "units", "format", "version",
          "theta_space", "beta_space", "note"}


@dataclasses.dataclass
class Params:
    """One hairstyle's parameters. theta float32 [theta_ws, w_dim] (W+) or [z_dim] when theta_space == "z";
    beta float32 [beta_ws, w_dim] (W+) or [w_dim] when beta_space == "w"; roots float32 [N, 3] metres, our
    frame, or None (roots come from elsewhere)."""
    theta: np.ndarray
    beta: np.ndarray
    roots: np.ndarray | None = None
    theta_space: str = "w+"          # "w+" | "z" (official random sample)
    beta_space: str = "w+"           # "w+" | "w" (official random sample)
    theta_seed: int | None = None
    beta_seed: int | None = None
    root_seed: int | None = None
    truncation: float | None = None  # psi the theta was sampled with (None: unknown / not sampled)
    config: str = ""                 # the model configuration's name ('compact', 'paper', 'tiny', ...)
    model: str = ""                  # the model file's path ('' = unknown or a random model)
    model_id: dict = dataclasses.field(default_factory=dict)  # {config, sha256} of the model
    note: str = ""
    extra: dict = dataclasses.field(default_factory=dict)


# ---- frames ----
def _transform(points, src, dst) -> np.ndarray:
    """(N, 3) points from frame src to dst with perm's frame transform (the one definition of the frames)."""
    R, scale = _perm.frame_transform(src, dst)
    p = np.asarray(points, np.float64).reshape(-1, 3)
    return ((p @ np.asarray(R, np.float64).T) * scale).astype(np.float32)


def official_from_ours(points) -> np.ndarray:
    """(N, 3) metres, our frame -> (N, 3) cm, official frame: (100 x, 100 z, -100 y). float32."""
    return _transform(points, "blender", "perm")


def ours_from_official(points) -> np.ndarray:
    """(N, 3) cm, official frame -> (N, 3) metres, our frame: (x_o, -z_o, y_o) / 100. float32."""
    return _transform(points, "perm", "blender")


# ---- model identity ----
def model_identity(model, path: str | None = None) -> dict:
    """{config, sha256}: the configuration's name and a SHA-256 of the model file (when `path` is a file),
    else of its configuration JSON and metadata (random models: same config, seed and codec -> same hash)."""
    native = getattr(model, "native", model)
    h = hashlib.sha256()
    if path and os.path.isfile(path):
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        kind = "file"
    else:
        h.update(str(native.config_json).encode())
        h.update(json.dumps(dict(native.metadata), sort_keys=True).encode())
        kind = "config+metadata"
    return {"config": str(native.name), "sha256": h.hexdigest(), "of": kind}


def from_model(model, theta, beta, roots=None, model_path: str = "", **fields) -> Params:
    """Params for latents of `model` (perm.Model or the bare perm._perm.PermModel), stamped with its identity."""
    native = getattr(model, "native", model)
    p = Params(theta=np.asarray(theta, np.float32), beta=np.asarray(beta, np.float32),
               roots=None if roots is None else np.asarray(roots, np.float32).reshape(-1, 3),
               config=str(native.name), model=model_path or "", model_id=model_identity(model, model_path),
               **fields)
    return validate(p, model)


# ---- validation ----
def _finite(a, where, key):
    if not np.isfinite(a).all():
        raise ValueError("%s: %s: expected finite values (found NaN or inf)" % (where, key))


def validate(p: Params, model=None, where: str = "parameters") -> Params:
    """Check p's arrays (dtype, shape, finiteness, spaces) and, given a model, their shapes against it.
    Returns p (arrays made float32 C-contiguous). Raises ValueError naming `where` and the key."""
    if p.theta_space not in ("w+", "z"):
        raise ValueError("%s: theta_space: expected 'w+' or 'z', got %r" % (where, p.theta_space))
    if p.beta_space not in ("w+", "w"):
        raise ValueError("%s: beta_space: expected 'w+' or 'w', got %r" % (where, p.beta_space))
    for key, space in (("theta", p.theta_space), ("beta", p.beta_space)):
        a = np.ascontiguousarray(getattr(p, key), np.float32)
        want = 2 if space == "w+" else 1
        if a.ndim != want or a.size == 0:
            raise ValueError("%s: %s: expected a %s array (%s), got shape %s" % (
                where, key, "2-D" if want == 2 else "1-D", "W+ [ws, w_dim]" if want == 2 else
                ("Z [z_dim]" if key == "theta" else "W [w_dim]"), tuple(a.shape)))
        _finite(a, where, key)
        setattr(p, key, a)
    if p.roots is not None:
        r = np.ascontiguousarray(p.roots, np.float32)
        if r.ndim != 2 or r.shape[1] != 3 or len(r) == 0:
            raise ValueError("%s: roots: expected shape (N, 3) with N >= 1, got %s" % (where, tuple(r.shape)))
        _finite(r, where, "roots")
        # Our frame, metres: roots lie on a head of ~0.1 m; cm or mm values are a units mistake.
        if np.abs(r).max() > 2.0:
            raise ValueError("%s: roots: expected metres in our frame (|x| <= 2 m), got values up to %.3g: "
                             "official files are cm (use import_official)" % (where, float(np.abs(r).max())))
        p.roots = r
    if p.truncation is not None and not (np.isfinite(p.truncation) and 0.0 <= float(p.truncation) <= 2.0):
        raise ValueError("%s: truncation: expected psi in 0..2, got %r" % (where, p.truncation))
    for key in ("theta_seed", "beta_seed", "root_seed"):
        v = getattr(p, key)
        if v is not None and (isinstance(v, bool) or int(v) != v or not 0 <= int(v) < 2 ** 63):
            raise ValueError("%s: %s: expected a non-negative integer, got %r" % (where, key, v))
    if model is not None:
        m = getattr(model, "native", model)
        want_t = (m.theta_ws, m.w_dim) if p.theta_space == "w+" else (m.z_dim,)
        # The residual VAE's w_dim equals the guide's in every configuration we ship (beta_avg says).
        bw = int(np.asarray(m.beta_avg()).shape[1])
        want_b = (m.beta_ws, bw) if p.beta_space == "w+" else (bw,)
        if tuple(p.theta.shape) != want_t:
            raise ValueError("%s: theta: expected shape %s for the model %r, got %s" % (
                where, list(want_t), m.name, list(p.theta.shape)))
        if tuple(p.beta.shape) != want_b:
            raise ValueError("%s: beta: expected shape %s for the model %r, got %s" % (
                where, list(want_b), m.name, list(p.beta.shape)))
    return p


def wplus(p: Params, model):
    """(theta, beta) float32 W+ for `model`: W+ latents as they are; an official Z theta mapped through the
    mapping network (truncated by p.truncation toward theta_avg, when given) and a W beta repeated over
    beta_ws rows."""
    validate(p, model)
    m = getattr(model, "native", model)
    if p.theta_space == "z":
        w = np.asarray(m.map(p.theta[None]), np.float32)[0]
        th = np.repeat(w[None], m.theta_ws, 0)
        if p.truncation is not None and float(p.truncation) != 1.0:
            avg = np.asarray(m.theta_avg(), np.float32)
            cutoff = int(json.loads(m.config_json).get("truncation_cutoff", -1))
            rows = slice(0, m.theta_ws if cutoff < 0 else min(cutoff, m.theta_ws))
            th[rows] = avg[rows] + float(p.truncation) * (th[rows] - avg[rows])
    else:
        th = p.theta
    be = np.repeat(p.beta[None], m.beta_ws, 0) if p.beta_space == "w" else p.beta
    return np.ascontiguousarray(th, np.float32), np.ascontiguousarray(be, np.float32)


# ---- ours (.json) ----
def _shaped(d, key, path, ndim=None):
    if key not in d:
        raise ValueError("%s: %s: missing" % (path, key))
    shape_key = key + "_shape"
    try:
        a = np.asarray(d[key], np.float64)
    except (TypeError, ValueError, OverflowError):  # OverflowError: an integer past float64's range
        raise ValueError("%s: %s: expected a list of numbers" % (path, key)) from None
    if a.dtype == object or a.ndim != 1:
        raise ValueError("%s: %s: expected a flat list of numbers" % (path, key))
    if shape_key in d:
        s = d[shape_key]
        if (not isinstance(s, list) or not s or not all(isinstance(x, int) and not isinstance(x, bool) and x > 0
                                                         for x in s)):
            raise ValueError("%s: %s: expected a list of positive integers, got %r" % (path, shape_key, s))
        if int(np.prod(s)) != a.size:
            raise ValueError("%s: %s: %d values do not fill %s %s" % (path, key, a.size, shape_key, s))
        a = a.reshape(s)
    elif ndim == 2:
        raise ValueError("%s: %s: missing (the shape of %s)" % (path, shape_key, key))
    _finite(a, path, key)
    return a.astype(np.float32)


def load_json(path: str, model=None) -> Params:
    """Read our parameter file (validated; against `model` when given)."""
    try:
        with open(path, "r", encoding="utf-8") as f:
            d = json.load(f)
    except OSError as err:
        raise ValueError("%s: cannot read (%s)" % (path, err.strerror or err)) from None
    except (ValueError, RecursionError) as err:
        # JSONDecodeError and UnicodeDecodeError are ValueErrors, as is an integer past Python's 4300 digits;
        # RecursionError: arrays nested thousands deep
        raise ValueError("%s: not a JSON parameter file (%s)" % (path, err)) from None
    if not isinstance(d, dict):
        raise ValueError("%s: expected a JSON object" % path)
    if d.get("format", FORMAT) != FORMAT:
        raise ValueError("%s: format: expected %r, got %r" % (path, FORMAT, d.get("format")))
    if "version" in d and (not isinstance(d["version"], int) or d["version"] > VERSION):
        raise ValueError("%s: version: expected an integer <= %d, got %r" % (path, VERSION, d["version"]))
    frame = d.get("frame")
    if frame != "blender":
        raise ValueError("%s: frame: expected 'blender' (metres, +Z up, face -Y), got %r" % (path, frame))
    if d.get("units", "m") != "m":
        raise ValueError("%s: units: expected 'm', got %r" % (path, d.get("units")))
    theta_space = d.get("theta_space", "w+")
    beta_space = d.get("beta_space", "w+")
    theta = _shaped(d, "theta", path, 2 if theta_space == "w+" else None)
    beta = _shaped(d, "beta", path, 2 if beta_space == "w+" else None)
    roots = None
    if d.get("roots") is not None:
        roots = _shaped(d, "roots", path)
        if roots.ndim == 1:
            if roots.size % 3:
                raise ValueError("%s: roots: expected N*3 values, got %d" % (path, roots.size))
            roots = roots.reshape(-1, 3)

    def seed(*keys):
        for k in keys:
            if d.get(k) is not None:
                v = d[k]
                if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                    raise ValueError("%s: %s: expected a non-negative integer, got %r" % (path, k, v))
                return v
        return None

    psi = d.get("truncation", d.get("psi"))
    if psi is not None and (isinstance(psi, bool) or not isinstance(psi, (int, float))):
        raise ValueError("%s: truncation: expected a number, got %r" % (path, psi))
    if isinstance(psi, int) and abs(psi) > 2:  # also keeps a 400-digit integer away from float()
        raise ValueError("%s: truncation: expected psi in 0..2, got an integer of %d digits" % (path, len(str(abs(psi)))))
    model_path = d.get("model", "")
    if not isinstance(model_path, str):
        raise ValueError("%s: model: expected the model file's path (a string), got %r" % (path, model_path))
    mid = d.get("model_id", {})
    if not isinstance(mid, dict):
        raise ValueError("%s: model_id: expected an object {config, sha256}" % path)
    config = d.get("config", "")
    if not isinstance(config, str):
        raise ValueError("%s: config: expected a configuration name (string)" % path)
    p = Params(theta=theta, beta=beta, roots=roots, theta_space=theta_space, beta_space=beta_space,
               theta_seed=seed("theta_seed", "seed"), beta_seed=seed("beta_seed", "seed"),
               root_seed=seed("root_seed"), truncation=None if psi is None else float(psi), config=config,
               model=model_path, model_id=mid, note=str(d.get("note", "")),
               extra={k: v for k, v in d.items() if k not in _KNOWN})
    return validate(p, model, path)


def save_json(path: str, p: Params, model=None) -> str:
    """Write our parameter file (atomically: a temporary file renamed). Returns path."""
    validate(p, model, path)
    d = dict(p.extra)
    d.update(format=FORMAT, version=VERSION, frame="blender", units="m", config=p.config, model=p.model,
             theta=p.theta.astype(np.float64).ravel().tolist(), theta_shape=list(p.theta.shape),
             beta=p.beta.astype(np.float64).ravel().tolist(), beta_shape=list(p.beta.shape))
    if p.theta_space != "w+":
        d["theta_space"] = p.theta_space
    if p.beta_space != "w+":
        d["beta_space"] = p.beta_space
    if p.roots is not None:
        d["roots"] = p.roots.astype(np.float64).ravel().tolist()
        d["roots_shape"] = [int(len(p.roots)), 3]
    for k in ("theta_seed", "beta_seed", "root_seed"):
        if getattr(p, k) is not None:
            d[k] = int(getattr(p, k))
    if p.truncation is not None:
        d["truncation"] = float(p.truncation)
    if p.model_id:
        d["model_id"] = dict(p.model_id)
    if p.note:
        d["note"] = p.note
    try:
        # float32 values printed from float64 round-trip exactly (repr is the shortest exact form).
        _perm.write_text_atomic(path, json.dumps(d) + "\n")
    except RuntimeError as err:
        raise ValueError(str(err)) from None  # names the path and the cause
    return path


# ---- official (.npz) ----
RANDOM_SAMPLE_NOTE = ("official random-sample layout: theta is a Z vector and beta a W vector (gen_samples.py); "
                      "the file has no roots, so roots come from elsewhere (the hair object's, or sampled on the "
                      "scalp)")


NPZ_MAX_MEMBERS = 16
NPZ_MAX_BYTES = 256 << 20  # per array; theta/beta are a few kB, roots of 1M strands 12 MB


def _read_npz(path: str) -> dict:
    """{name: array} of an official .npz, each member's declared shape checked against its stored size (and
    NPZ_MAX_BYTES) before numpy allocates it: a 600-byte archive can declare 2^40 elements."""
    try:
        with zipfile.ZipFile(path) as zf:
            # (ZipInfo.is_dir indexes the name: a member with an empty name would raise IndexError)
            infos = [i for i in zf.infolist() if not i.filename.endswith("/")]
            if len(infos) > NPZ_MAX_MEMBERS:
                raise ValueError("%s: %d members, at most %d expected (theta, beta, roots)" % (path, len(infos), NPZ_MAX_MEMBERS))
            out = {}
            for info in infos:
                name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                if info.file_size > NPZ_MAX_BYTES + 4096:
                    raise ValueError("%s: %s: %d bytes uncompressed, more than the %d MB limit" % (
                        path, name, info.file_size, NPZ_MAX_BYTES >> 20))
                with zf.open(info) as f:
                    try:
                        version = np.lib.format.read_magic(f)
                        if version == (1, 0):
                            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
                        elif version == (2, 0):
                            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
                        else:
                            raise ValueError("npy format version %s" % (version,))
                    except ValueError as err:
                        raise ValueError("%s: %s: not a .npy array (%s)" % (path, name, err)) from None
                    if dtype.hasobject:
                        raise ValueError("%s: %s: object arrays are not read (allow_pickle is off)" % (path, name))
                    count = 1
                    for d in shape:
                        count *= int(d)
                    need = count * dtype.itemsize
                    have = info.file_size - f.tell()
                    if need > NPZ_MAX_BYTES or need > have:
                        raise ValueError("%s: %s: declares shape %s of %s (%d bytes) but holds %d bytes%s" % (
                            path, name, list(shape), dtype, need, have,
                            " (limit %d MB)" % (NPZ_MAX_BYTES >> 20) if need > NPZ_MAX_BYTES else ""))
                    data = f.read(need)
                    if len(data) != need:
                        raise ValueError("%s: %s: truncated (%d of %d bytes)" % (path, name, len(data), need))
                    a = np.frombuffer(data, dtype=dtype, count=count)
                    out[name] = a.reshape(shape, order="F" if fortran else "C")
            return out
    except (OSError, zipfile.BadZipFile, zlib.error, EOFError, RuntimeError, NotImplementedError) as err:
        # zlib.error: a deflated member's data is corrupt (zipfile lets it through unwrapped)
        raise ValueError("%s: not a readable .npz (%s)" % (path, err)) from None


def import_official(path: str, model=None) -> Params:
    """Read an official parameter .npz: theta [8, 512] + beta [14, 512] (W+) + roots [N, 3] cm (official
    frame, converted to ours), or the random-sample layout theta [512] (Z) + beta [512] (W) without roots.
    A leading batch dimension of 1 on a 3-D array is accepted."""
    if not os.path.isfile(path):
        raise ValueError("%s: file not found" % path)
    if not zipfile.is_zipfile(path):
        raise ValueError("%s: not an .npz file (expected a numpy zip archive with theta, beta[, roots])" % path)
    arrays = _read_npz(path)
    for key in ("theta", "beta"):
        if key not in arrays:
            raise ValueError("%s: %s: missing (keys: %s)" % (path, key, ", ".join(sorted(arrays)) or "none"))

    def arr(key):
        a = arrays[key]
        if a.dtype.kind not in "fiu":
            raise ValueError("%s: %s: expected numbers, got dtype %s" % (path, key, a.dtype))
        a = a.astype(np.float64)
        if a.ndim == 3 and a.shape[0] == 1:
            a = a[0]  # a batch dimension of 1 (gen_from_parameters adds one)
        _finite(a, path, key)
        return a

    theta, beta = arr("theta"), arr("beta")
    if theta.ndim not in (1, 2):
        raise ValueError("%s: theta: expected [ws, w_dim] (W+) or [z_dim] (Z), got shape %s" % (path, list(theta.shape)))
    if beta.ndim not in (1, 2):
        raise ValueError("%s: beta: expected [ws, w_dim] (W+) or [w_dim] (W), got shape %s" % (path, list(beta.shape)))
    if theta.ndim != beta.ndim:
        raise ValueError("%s: theta %s and beta %s: expected both W+ (2-D) or both a random sample (1-D)" % (
            path, list(theta.shape), list(beta.shape)))
    roots = None
    if "roots" in arrays:
        r = arr("roots")
        if r.ndim != 2 or r.shape[1] != 3:
            raise ValueError("%s: roots: expected [N, 3] (cm, official frame), got shape %s" % (path, list(r.shape)))
        roots = ours_from_official(r)
    sample = theta.ndim == 1
    p = Params(theta=theta.astype(np.float32), beta=beta.astype(np.float32), roots=roots,
               theta_space="z" if sample else "w+", beta_space="w" if sample else "w+",
               note=RANDOM_SAMPLE_NOTE if sample and roots is None else "",
               extra={"source": "official npz"})
    if not sample and roots is None:
        p.note = "official W+ parameters without roots: roots come from elsewhere"
    return validate(p, model, path)


def export_official(path: str, p: Params, model=None) -> str:
    """Write the official layout: theta, beta (as stored: W+ [ws, w_dim], or Z / W vectors), roots [N, 3] cm
    in the official frame (omitted when p has none). Returns path."""
    validate(p, model, path)
    out = {"theta": p.theta.astype(np.float32), "beta": p.beta.astype(np.float32)}
    if p.roots is not None:
        out["roots"] = official_from_ours(p.roots)
    if not path.endswith(".npz"):
        raise ValueError("%s: expected a .npz path for the official layout" % path)
    buf = io.BytesIO()
    np.savez(buf, **out)
    try:
        _perm.write_file_atomic(path, buf.getvalue())
    except (OSError, RuntimeError) as err:
        raise ValueError("%s: cannot write (%s)" % (path, getattr(err, "strerror", None) or err)) from None
    return path


# ---- by extension ----
def load(path: str, model=None) -> Params:
    """Our .json or an official .npz (by extension; a zip archive is read as .npz whatever its name)."""
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext == ".npz" or (os.path.isfile(path) and zipfile.is_zipfile(path)):
        return import_official(path, model)
    if ext == ".json" or ext == "":
        return load_json(path, model)
    raise ValueError("%s: unknown parameter file type %r (expected .json or .npz)" % (path, ext))


def save(path: str, p: Params, model=None) -> str:
    """Our .json, or the official .npz layout (by extension)."""
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext == ".npz":
        return export_official(path, p, model)
    if ext == ".json":
        return save_json(path, p, model)
    raise ValueError("%s: unknown parameter file type %r (expected .json or .npz)" % (path, ext))
