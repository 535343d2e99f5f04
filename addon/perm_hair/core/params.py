"""The parameters of one Perm hair object and how they become latents (bpy-free).

θ = θ_base + Σ_i a_i σ_i d_i   (W+ [theta_ws, w_dim]; d_i the PCA directions of W)
β = β_base + Σ_j b_j σ_j e_j   (W+ [beta_ws, w_dim])
The bases are what last set the hair: a seed (θ_base = T(seed_θ, ψ), T = model.sample_theta; β_base =
B(seed_β | seed_θ)), a fit, a curl transfer, an interpolation or an imported file. Sliders are offsets from
them, so they never throw a fitted haircut away.
B: the seed's β draw; with beta_rule and a model with a β rejection rule, drawn for the haircut of seed_θ at
ψ 1 (redrawn while it spoils that haircut: ModelEntry.beta_base), so ψ and the θ sliders never move the curls.
Slider values a_i, b_j are in units of σ. Every field is validated (ValueError naming the field).
"""
from dataclasses import dataclass, field, asdict

import json
import math
import numpy as np

from .model import MAX_DIRECTIONS

ROOTS_MIN, ROOTS_MAX = 1000, 100000
POINTS_MIN, POINTS_MAX = 4, 100


@dataclass
class HairParams:
    model_path: str = ""           # '' = the shipped default
    seed_theta: int = 0
    seed_beta: int = 0
    truncation: float = 0.7        # ψ
    theta_sliders: list = field(default_factory=lambda: [0.0] * MAX_DIRECTIONS)  # σ units
    beta_sliders: list = field(default_factory=lambda: [0.0] * MAX_DIRECTIONS)
    roots: int = 10000             # density: strands on the scalp
    root_seed: int = 0
    points: int = 32               # points per strand written to Blender (model strands have 100)
    radius: float = 0.0001         # root radius, metres
    show_guides: bool = False
    beta_rule: bool = True         # draw β for seed_θ's haircut under the model's β rejection rule
    preview_fraction: float = 0.25  # share of strands updated while a slider is being dragged
    smooth_k: int = 64             # strand coefficients kept (64 = no smoothing; fewer = smoother)

    def validate(self):
        def num(name, lo, hi, integer=False):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise ValueError("parameter %s: expected a number, got %r" % (name, v))
            try:
                finite = math.isfinite(float(v))
            except OverflowError:  # a Python int past float's range (a crafted .blend or JSON)
                raise ValueError("parameter %s: expected %s..%s, got a %d-digit number"
                                 % (name, lo, hi, len(str(abs(int(v)))))) from None
            if not finite:
                raise ValueError("parameter %s: expected a number, got %r" % (name, v))
            if integer and int(v) != v:
                raise ValueError("parameter %s: expected an integer, got %r" % (name, v))
            # Blender's float properties hold float32: compare as float32, so a property set to its own limit
            # (radius 1e-6 holds 9.99999997e-07) is accepted.
            # (a value past float32's range is out of every range here, and must not reach the cast)
            ok = lo <= v <= hi if integer else (abs(float(v)) <= float(np.finfo(np.float32).max) and
                                                np.float32(lo) <= np.float32(v) <= np.float32(hi))
            if not ok:
                raise ValueError("parameter %s: expected %s..%s, got %s" % (name, lo, hi, _show(v)))
        num("seed_theta", 0, 2 ** 31 - 1, True)
        num("seed_beta", 0, 2 ** 31 - 1, True)
        num("root_seed", 0, 2 ** 31 - 1, True)
        num("truncation", 0.0, 2.0)
        num("roots", ROOTS_MIN, ROOTS_MAX, True)
        num("points", POINTS_MIN, POINTS_MAX, True)
        num("radius", 1e-6, 0.01)
        num("preview_fraction", 0.01, 1.0)
        num("smooth_k", 1, 64, True)
        for name in ("theta_sliders", "beta_sliders"):
            try:
                a = np.asarray(getattr(self, name), np.float64)
            except (TypeError, ValueError, OverflowError):  # strings, nested lists, ints past float's range
                a = np.full(1, np.nan)
            if a.ndim != 1 or len(a) > MAX_DIRECTIONS or not np.isfinite(a).all() or (np.abs(a) > 10).any():
                raise ValueError("parameter %s: expected up to %d finite values in -10..10" % (name, MAX_DIRECTIONS))
        for name in ("show_guides", "beta_rule"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError("parameter %s: expected true or false, got %r" % (name, getattr(self, name)))
        if not isinstance(self.model_path, str):
            raise ValueError("parameter model_path: expected a string")
        return self

    def to_dict(self):
        d = asdict(self)
        d["theta_sliders"] = [float(x) for x in self.theta_sliders]
        d["beta_sliders"] = [float(x) for x in self.beta_sliders]
        return d

    @classmethod
    def from_dict(cls, d):
        if not isinstance(d, dict):
            raise ValueError("parameters: expected a JSON object of fields, got %s" % type(d).__name__)
        known = {k: v for k, v in dict(d).items() if k in cls.__dataclass_fields__}
        unknown = set(dict(d)) - set(known)
        if unknown:
            raise ValueError("parameters: unknown field(s) %s" % ", ".join(sorted(unknown)))
        return cls(**known).validate()

    @classmethod
    def from_json(cls, text):
        """from_dict of a JSON text (what a hair object stores); ValueError for text that is no JSON object."""
        try:
            d = json.loads(text)
        except (TypeError, ValueError, RecursionError) as err:
            # ValueError: JSONDecodeError, bad UTF-8 bytes, an integer past 4300 digits; RecursionError: arrays
            # nested thousands deep; TypeError: not a str or bytes
            raise ValueError("parameters: not a JSON object of fields (%s)" % err) from None
        return cls.from_dict(d)


def _show(v):
    """A value as the user typed it: float32 noise trimmed (1e-06, not 9.999999974752427e-07)."""
    if isinstance(v, (float, np.floating)):
        return "%.7g" % float(v)
    return str(v)


def _offset(dirs, sigma, sliders):
    a = np.zeros(len(dirs), np.float32)
    s = np.asarray(sliders, np.float32)[: len(dirs)]
    a[: len(s)] = s
    return (a * sigma) @ dirs  # [D]: w_dim (one offset for every layer) or theta_ws * w_dim (W+)


def theta_base(entry, p):
    """The seed's haircut: W+ θ [theta_ws, w_dim] float32 = T(seed_θ, ψ), without the sliders."""
    return np.asarray(entry.model.sample_theta(int(p.seed_theta), truncation=float(p.truncation)), np.float32)


def beta_base(entry, p):
    """The seed's curls: W+ β [beta_ws, w_dim] float32 = B(seed_β | seed_θ), without the sliders."""
    return np.asarray(entry.beta_base(p.seed_beta, p.seed_theta if p.beta_rule else None)[0], np.float32)


def with_theta_sliders(entry, base, p):
    """base θ + Σ a_i σ_i d_i: the sliders are offsets from the object's base haircut (whatever set it)."""
    base = np.asarray(base, np.float32)
    off = _offset(entry.theta_dirs, entry.theta_sigma, p.theta_sliders).reshape(-1, base.shape[-1])
    return (base + off).astype(np.float32)


def with_beta_sliders(entry, base, p):
    """base β + Σ b_j σ_j e_j (one offset for every W+ layer)."""
    base = np.asarray(base, np.float32)
    return (base + _offset(entry.beta_dirs, entry.beta_sigma, p.beta_sliders)[None]).astype(np.float32)


def theta_latent(entry, p):
    """W+ θ [theta_ws, w_dim] float32 of a seed-made hair: its seed's haircut plus the sliders."""
    return with_theta_sliders(entry, theta_base(entry, p), p)


def beta_latent(entry, p):
    """W+ β [beta_ws, w_dim] float32 of a seed-made hair: its seed's curls plus the sliders."""
    return with_beta_sliders(entry, beta_base(entry, p), p)
