"""perm.Model: the Perm model M(theta, beta, R) with the conveniences around the native PermModel.

Frames and units: ours everywhere (metres, +Z up, face toward -Y). Latents are float32 numpy arrays:
theta and beta in W (w_dim,) or W+ (ws, w_dim). Every heavy call releases the GIL; one call at a time per
model (calls from several threads are serialised).
"""
from __future__ import annotations

import json
import os
import threading

import numpy as np

from . import _perm

__all__ = ["Model", "assets_dir", "default_head", "default_codec", "default_model_path"]

_head_cache: dict = {}
_head_lock = threading.Lock()


def assets_dir() -> str:
    """The assets folder: $PERM_ASSETS_DIR, else the repository's assets/ found above this package."""
    env = os.environ.get("PERM_ASSETS_DIR")
    if env:
        return env
    here = os.path.dirname(os.path.abspath(__file__))
    for _ in range(6):
        cand = os.path.join(here, "assets")
        if os.path.isfile(os.path.join(cand, "head", "head.obj")):
            return cand
        here = os.path.dirname(here)
    raise FileNotFoundError("assets folder not found: set PERM_ASSETS_DIR to the repository's assets/")


def default_head(head_dir: str | None = None) -> "_perm.Head":
    """Our head (assets/head), loaded once per folder."""
    d = os.path.abspath(head_dir or os.path.join(assets_dir(), "head"))
    with _head_lock:
        if d not in _head_cache:
            _head_cache[d] = _perm.Head.load(d)
        return _head_cache[d]


def default_model_path() -> str | None:
    """assets/models/perm_compact.safetensors when it is shipped, else None."""
    p = os.path.join(assets_dir(), "models", "perm_compact.safetensors")
    return p if os.path.isfile(p) else None


def default_codec(head=None) -> "_perm.StrandCodec":
    """The shipped codec (assets/models/codec.safetensors), else one fitted on a few groom-engine styles."""
    p = os.path.join(assets_dir(), "models", "codec.safetensors")
    if os.path.isfile(p):
        return _perm.StrandCodec.load(p)
    head = head or default_head()
    env = _perm.GroomEnvironment(head)
    pos, normals, _ = head.sample_roots(800, seed=1)
    strands = []
    for seed in range(6):
        s, _has_hair = env.grow(_perm.groom_sample_style(seed), pos, normals, 100)
        strands.append(s)
    return _perm.StrandCodec.fit(strands, 64, True)


class Model:
    """The Perm model. Build with Model.load(path) or Model.random(config)."""

    def __init__(self, native: "_perm.PermModel"):
        self._m = native

    # ---- construction ----
    @classmethod
    def load(cls, path: str | None = None, head_dir: str | None = None) -> "Model":
        """Load a model file (default: the shipped compact model). ValueError names the first defect."""
        if path is None:
            path = default_model_path()
            if path is None:
                raise FileNotFoundError("no model file given and none shipped in assets/models/")
        if not os.path.isfile(path):
            raise FileNotFoundError(f"model file not found: {path}")
        return cls(_perm.PermModel.load(os.fspath(path), default_head(head_dir)))

    @classmethod
    def random(cls, config: str = "compact", seed: int = 0, codec=None, head_dir: str | None = None) -> "Model":
        """Random weights in a named configuration ('compact', 'tiny', 'paper'): for tests and demos."""
        head = default_head(head_dir)
        return cls(_perm.PermModel.random(config, int(seed), codec or default_codec(head), head))

    def save(self, path: str, metadata: dict | None = None) -> None:
        self._m.save(os.fspath(path), {str(k): str(v) for k, v in (metadata or {}).items()})

    # ---- description ----
    @property
    def config(self) -> dict:
        return json.loads(self._m.config_json)

    @property
    def metadata(self) -> dict:
        return dict(self._m.metadata)

    @property
    def native(self) -> "_perm.PermModel":
        return self._m

    name = property(lambda self: self._m.name)
    w_dim = property(lambda self: self._m.w_dim)
    z_dim = property(lambda self: self._m.z_dim)
    theta_ws = property(lambda self: self._m.theta_ws)
    beta_ws = property(lambda self: self._m.beta_ws)
    guide_resolution = property(lambda self: self._m.guide_resolution)
    texture_resolution = property(lambda self: self._m.texture_resolution)
    codec = property(lambda self: self._m.codec)

    def parameter_counts(self):
        return tuple(self._m.parameter_counts())

    # ---- latents ----
    def map(self, z) -> np.ndarray:
        return self._m.map(np.ascontiguousarray(z, np.float32))

    def theta_avg(self) -> np.ndarray:
        return self._m.theta_avg()

    def beta_avg(self) -> np.ndarray:
        return self._m.beta_avg()

    def sample_theta(self, seed: int, truncation: float = 1.0) -> np.ndarray:
        return self._m.sample_theta(int(seed), float(truncation))

    def sample_beta(self, seed: int, theta=None) -> np.ndarray:
        if theta is None:
            return self._m.sample_beta(int(seed))
        return self._m.sample_beta(int(seed), np.ascontiguousarray(theta, np.float32))

    def beta_rejection(self):
        return self._m.beta_rejection()

    def set_beta_rejection(self, max_share, margin: float = 0.002, min_length: float = 0.01, max_tries: int = 8,
                           max_curvature: float = 0.0, kink_min_reach: float = 0.0):
        self._m.set_beta_rejection(None if max_share is None else float(max_share), float(margin), float(min_length),
                                   int(max_tries), float(max_curvature), float(kink_min_reach))

    def hair_artefact_share(self, theta, beta, margin: float = 0.002, min_length: float = 0.01,
                            max_curvature: float = 0.0, kink_min_reach: float = 0.0) -> float:
        return self._m.hair_artefact_share(np.ascontiguousarray(theta, np.float32),
                                           np.ascontiguousarray(beta, np.float32), float(margin), float(min_length),
                                           float(max_curvature), float(kink_min_reach))

    def last_beta_draws(self) -> int:
        return self._m.last_beta_draws()

    def beta_prior(self):
        return self._m.beta_prior()

    def set_beta_prior(self, mean, axes=None, weights=None):
        self._m.set_beta_prior(mean, axes, weights)

    def beta_prior_weights(self):
        return self._m.beta_prior_weights()

    def theta_prior(self):
        return self._m.theta_prior()

    def theta_prior_space(self):
        return self._m.theta_prior_space()

    def set_theta_prior(self, mean, axes=None, space="w", centres=None, bandwidth: float = 1.0):
        self._m.set_theta_prior(mean, axes, space, centres, float(bandwidth))

    def theta_prior_centres(self):
        return self._m.theta_prior_centres()

    def beta_centres(self):
        return self._m.beta_centres()

    def set_beta_centres(self, centres, bandwidth: float = 0.5):
        self._m.set_beta_centres(None if centres is None else np.ascontiguousarray(centres, np.float32),
                                 float(bandwidth))

    def theta_rejection(self):
        return self._m.theta_rejection()

    def set_theta_rejection(self, max_share, margin: float = 0.002, max_tries: int = 32, centre_tries: int = 1,
                            shrink: float = 1.0):
        self._m.set_theta_rejection(None if max_share is None else float(max_share), float(margin), int(max_tries),
                                    int(centre_tries), float(shrink))

    def guide_penetration_share(self, theta, margin: float = 0.002) -> float:
        return self._m.guide_penetration_share(np.ascontiguousarray(theta, np.float32), float(margin))

    def last_theta_draws(self) -> int:
        return self._m.last_theta_draws()

    def sample(self, seed: int, truncation: float = 1.0, shared_draw: bool = False):
        return self._m.sample(int(seed), float(truncation), bool(shared_draw))

    def encode_beta(self, residual, mask) -> np.ndarray:
        return self._m.encode_beta(np.ascontiguousarray(residual, np.float32), np.ascontiguousarray(mask, np.float32))

    # ---- M ----
    def generate(self, theta, beta, roots, filter: bool = True, min_length: float = 0.01,
                 mask_threshold: float = 0.5):
        out = self._m.generate(theta, beta, np.ascontiguousarray(roots, np.float32), bool(filter),
                               float(min_length), float(mask_threshold))
        self._timings = dict(out.timings)
        return out

    def generate_points(self, theta, beta, roots, points: int, out=None, filter: bool = True,
                        min_length: float = 0.01, mask_threshold: float = 0.5, coeffs: int = 64):
        """The narrow call (what the add-on uses): (points float32 (N, points, 3), report dict; the timings go to
        last_timings()) with one strand
        per root in root order, dropped strands collapsed onto their roots, kept strands resampled to `points`
        and smoothed to their first `coeffs` coefficients. Without out: a new array of the caller's own (over a
        buffer the model reuses once the array is dropped, so repeated calls fault no fresh pages). out: a
        writeable C-contiguous float32 array (N, points, 3) or (N * points, 3) to write into instead (the caller
        then decides when it is overwritten); ValueError says what does not fit."""
        pts, report, timings = self._m.generate_points(theta, beta, np.ascontiguousarray(roots, np.float32),
                                                       int(points), out, bool(filter), float(min_length),
                                                       float(mask_threshold), int(coeffs))
        self._timings = dict(timings)
        return pts, dict(report)

    def guide_strands(self):
        return self._m.guide_strands()

    def release_buffers(self) -> None:
        self._m.release_buffers()

    def generate_points_on(self, head, theta, beta, roots, points: int, **options):
        """generate_points on a user's head (perm.UserHead): roots (N, 3) on its mesh, in its frame and units; the
        model grows the hair on our head where those roots map to, and it is carried onto the user's mesh (roots
        exact, pushed out of the head). Returns (points (N, points, 3) in the user's frame, report)."""
        roots = np.ascontiguousarray(roots, np.float32)
        pts, report = self.generate_points(theta, beta, head.template_roots(roots), points, **options)
        head.carry_strands(pts, roots)
        return pts, report

    @property
    def grad_enabled(self) -> bool:
        return self._m.grad_enabled

    @grad_enabled.setter
    def grad_enabled(self, on: bool):
        self._m.grad_enabled = bool(on)

    @property
    def residual_bf16(self) -> bool:
        return self._m.residual_bf16

    @residual_bf16.setter
    def residual_bf16(self, on: bool):
        self._m.residual_bf16 = bool(on)

    def backward(self, grad_points, grad_texture=None):
        return self._m.backward(np.ascontiguousarray(grad_points, np.float32),
                                None if grad_texture is None else np.ascontiguousarray(grad_texture, np.float32))

    def fit3d(self, target, progress=None, **options):
        return self._m.fit3d(target, progress=progress, **options)

    def fit_image(self, roots, camera, image=None, mask=None, progress=None, cancel=None, **options) -> dict:
        """Fit theta, beta (W+) to a single view: the hair `mask` and the orientation map of `image` seen by
        `camera` (perm.Camera), strands grown at `roots` (N, 3) metres, our frame.

        image: uint8 (H, W[, C]) (None: a grey image of the mask's size, mask term only); mask: (H, W) uint8,
        bool or float in [0, 1] (None: the image's alpha). cancel: an object with is_set() (threading.Event)
        polled every step. progress(step, total, terms) may return False to stop. options: sdf, occlude,
        push_out (for a user's head: render the hair pushed out of the head, as the carry shows it),
        init_theta_from_prior (start at the kernel θ prior's centre that matches best), centre_learning_rate,
        warmup_steps, steps, learning_rate, weight_decay, orientation_weight, mask_bce_weight, penetration_weight, radius_px, opacity, theta0, beta0 (see perm._perm.PermModel.fit_image). Returns its dict."""
        if mask is not None:
            m = np.asarray(mask)
            if m.dtype == bool:
                m = m.astype(np.uint8) * 255
            elif m.dtype.kind == "f":
                if not np.isfinite(m).all():
                    raise ValueError("mask: expected finite values in [0, 1]")
                m = (np.clip(m, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
            mask = np.ascontiguousarray(m, np.uint8) if m.dtype != np.uint8 else np.ascontiguousarray(m)
        if image is None:
            if mask is None:
                raise ValueError("fit_image: give an image (its alpha is the mask) or a mask")
            image = np.full(mask.shape[:2], 128, np.uint8)
            options.setdefault("orientation_weight", 0.0)  # a flat image has no orientations to match
        image = np.ascontiguousarray(image)
        if image.dtype != np.uint8:
            raise TypeError("image: expected a uint8 array (H, W[, C]), got dtype %s" % image.dtype)
        cb = progress
        if cancel is not None:
            def cb(step, total, terms):
                if cancel.is_set():
                    return False
                return True if progress is None else progress(step, total, terms)
        for k in ("theta0", "beta0"):
            if options.get(k) is not None:
                options[k] = np.ascontiguousarray(options[k], np.float32)
        return self._m.fit_image(np.ascontiguousarray(roots, np.float32), camera, image, mask, progress=cb, **options)

    def last_timings(self) -> dict:
        return dict(getattr(self, "_timings", {}))

    def __repr__(self) -> str:
        return f"perm.Model({self.name!r}, theta W+ {self.theta_ws}x{self.w_dim}, beta W+ {self.beta_ws}x{self.w_dim})"


def _native_doc(name: str) -> str:
    """The docstring of PermModel.<name> without pybind11's signature line: its text is the doc comment of the
    C++ header (native/include/perm/model/perm.h, through src/docstrings.inl), written once there."""
    doc = getattr(_perm.PermModel, name).__doc__ or ""
    if doc.startswith(name + "("):  # "name(self: ..., ...) -> ...\n\n<text>"
        doc = doc.split("\n\n", 1)[1] if "\n\n" in doc else ""
    return doc.strip()


# Model's methods that only pass their arguments on (as float32 arrays) show the native method's docstring.
for _name in ("map", "sample_beta", "beta_rejection", "set_beta_rejection", "hair_artefact_share", "last_beta_draws",
              "beta_prior", "set_beta_prior", "beta_prior_weights", "theta_prior", "theta_prior_space",
              "set_theta_prior", "theta_prior_centres", "beta_centres", "set_beta_centres", "theta_rejection", "set_theta_rejection",
              "guide_penetration_share", "last_theta_draws", "sample", "guide_strands", "release_buffers",
              "grad_enabled", "residual_bf16", "backward", "fit3d", "generate", "theta_avg", "beta_avg", "sample_theta",
              "encode_beta", "parameter_counts", "save"):
    _attr = Model.__dict__[_name]
    if isinstance(_attr, property):
        setattr(Model, _name, property(_attr.fget, _attr.fset, _attr.fdel, _native_doc(_name)))
    else:
        _attr.__doc__ = _native_doc(_name)
del _name, _attr
