"""Models and their slider directions (bpy-free).

``get_model(path)`` loads (and caches) a Perm model file; an empty path means the shipped default
(``assets/models/*.safetensors`` when there is one, else ``perm.Model.random("compact")``).

Directions: θ sliders move along the principal directions of W (PCA of mapped samples z ~ N(0, I)), scaled
by each direction's standard deviation, so slider value 1 = one σ. β: a model with a β prior (our trained
models: a Gaussian fitted to the encoder's posterior) gives its principal axes and their σ, largest first (a
mixture prior: those of its overall covariance); one without (the official checkpoints: β ~ N(0, I), isotropic) gives a fixed seeded orthonormal basis, σ = 1.
Both are applied to every W+ row.
"""
import os

import numpy as np

from . import native

MAX_DIRECTIONS = 16
PCA_SAMPLES = 2048

_models = {}  # key -> ModelEntry


class ModelEntry:
    """A loaded model plus what the add-on derives from it once (directions)."""

    def __init__(self, model, key):
        self.model = model
        self.key = key
        self.theta_dirs, self.theta_sigma, self.theta_var = theta_directions(model)
        self.beta_dirs, self.beta_sigma, self.beta_var = beta_directions(model)
        self._beta_bases = {}  # (seed_β, seed_θ or None) -> (β [beta_ws, w_dim] float32, draws)

    @property
    def beta_rule(self):
        """The model's β rejection rule (dict), or None (official checkpoints)."""
        return self.model.beta_rejection()

    def beta_base(self, seed_beta, seed_theta=None):
        """(β, draws): the seed's β before the sliders. With seed_theta and a β rule, β is drawn for the haircut
        of θ seed seed_theta at ψ 1 (sample_beta(seed_β, θ): redrawn from the same stream while it spoils that
        haircut), so ψ and the θ sliders never redraw it; otherwise from the seed alone (draws 1). Cached: each
        redraw costs a D forward and a decode (~30 ms)."""
        key = (int(seed_beta), None if seed_theta is None or self.beta_rule is None else int(seed_theta))
        if key not in self._beta_bases:
            if key[1] is None:
                base, draws = self.model.sample_beta(key[0]), 1
            else:
                theta = np.asarray(self.model.sample_theta(key[1], truncation=1.0), np.float32)
                base = self.model.sample_beta(key[0], theta)
                draws = int(self.model.last_beta_draws())
            if len(self._beta_bases) >= 256:
                self._beta_bases.pop(next(iter(self._beta_bases)))
            self._beta_bases[key] = (np.asarray(base, np.float32), draws)
        return self._beta_bases[key]

    @property
    def name(self):
        return getattr(self.model, "name", self.key)

    def theta_names(self):
        return ["PC%d (%.0f%%)" % (i + 1, 100 * v) for i, v in enumerate(self.theta_var)]

    def beta_names(self):
        if self.beta_var is None:
            return ["Curl %d" % (i + 1) for i in range(len(self.beta_sigma))]
        return ["Curl %d (%.0f%%)" % (i + 1, 100 * v) for i, v in enumerate(self.beta_var)]


def default_model_path():
    """The shipped model file (perm_compact.safetensors next to the add-on or in assets/models), or ''
    (random compact weights) when none ships yet."""
    for base in (os.path.join(native.HERE, "models"), os.path.join(native.REPO, "assets", "models"),
                 os.environ.get("PERM_ASSETS_DIR") and os.path.join(os.environ["PERM_ASSETS_DIR"], "models")):
        if base and os.path.isfile(os.path.join(base, "perm_compact.safetensors")):
            return os.path.join(base, "perm_compact.safetensors")
    return ""


def head_dir():
    for d in (os.environ.get("PERM_ASSETS_DIR") and os.path.join(os.environ["PERM_ASSETS_DIR"], "head"),
              os.path.join(native.HERE, "assets", "head"), os.path.join(native.REPO, "assets", "head")):
        if d and os.path.isfile(os.path.join(d, "head.obj")):
            return d
    raise RuntimeError("Perm Hair: our head (assets/head/head.obj) was not found in the add-on's folder: install "
                       "the add-on from the zip that addon/tools/package.py builds (it carries the head and the "
                       "model), or point PERM_ASSETS_DIR at a checkout's assets/ folder")


def use_fast_residual(model, system_info):
    """Turn D's bfloat16 inference on for a 'paper' model where the CPU has AVX512-BF16; returns whether it did.

    A paper model's D is most of a β update (~0.6 s at 10k strands) and runs ~20 % faster in bfloat16 with
    points moving < 0.1 mm (docs/MODEL.md, "bfloat16 D"); the compact model gains nothing and stays float32, as do
    modules from before the setting."""
    if getattr(model, "name", "") != "paper" or not system_info.get("bf16") or not hasattr(model, "residual_bf16"):
        return False
    model.residual_bf16 = True
    return True


def get_model(path=""):
    """ModelEntry for a model file ('' = default). Raises RuntimeError/ValueError naming the file."""
    perm = native.require()
    path = path or default_model_path()
    key = os.path.abspath(path) if path else "<random compact>"
    if key in _models:
        return _models[key]
    if path:
        if not os.path.isfile(path):
            raise RuntimeError("%s: model file not found" % path)
        model = perm.Model.load(path, head_dir=head_dir())
        use_fast_residual(model, perm.system_info() if hasattr(perm, "system_info") else {})
    else:
        model = perm.Model.random(config="compact", seed=0, head_dir=head_dir())
    entry = ModelEntry(model, key)
    _models[key] = entry
    return entry


def forget_models():
    _models.clear()


def _prior_directions(axes, count):
    """(dirs, sigma, variance ratio) of a Gaussian prior's axes (k, D) (rows √λ·v), or None if all vanish."""
    axes = np.asarray(axes, np.float64).reshape(len(axes), -1)
    norms = np.linalg.norm(axes, axis=1)
    total = float((norms ** 2).sum())
    keep = np.flatnonzero(norms > 1e-6 * max(norms.max(), 1e-30))[:count]
    if not len(keep) or total <= 0:
        return None
    dirs = axes[keep] / norms[keep, None]
    return (dirs.astype(np.float32), norms[keep].astype(np.float32), (norms[keep] ** 2 / total).astype(np.float32))


def theta_directions(model, count=MAX_DIRECTIONS, samples=PCA_SAMPLES, seed=12345):
    """(dirs [k, D] orthonormal, sigma [k], variance ratio [k]) of θ's distribution.

    With a θ prior in W or W+: its principal axes (D = w_dim in W, theta_ws * w_dim in W+, flattened).
    Otherwise the principal directions of W = mapping(z) (D = w_dim, the same offset on every layer), with
    z ~ N(0, I), or z from the θ prior when it lives in Z."""
    prior = model.theta_prior() if hasattr(model, "theta_prior") else None
    in_z = prior is not None and model.theta_prior_space() == "z"
    if prior is not None and not in_z:
        found = _prior_directions(prior[1], count)
        if found is not None:
            return found
    z_dim = getattr(model, "z_dim", model.w_dim)
    z = np.random.default_rng(seed).standard_normal((samples, z_dim))
    if in_z:
        mean, axes = (np.asarray(a, np.float64) for a in prior)
        z = mean + z[:, : len(axes)] @ axes
    z = z.astype(np.float32)
    w = np.asarray(model.map(z), np.float64)
    w -= w.mean(0)
    # SVD of the centred samples: rows of vt are the principal directions, s**2/(n-1) their variances.
    _, s, vt = np.linalg.svd(w, full_matrices=False)
    var = s ** 2 / (samples - 1)
    k = min(count, len(s))
    return (vt[:k].astype(np.float32), np.sqrt(var[:k]).astype(np.float32),
            (var[:k] / var.sum()).astype(np.float32))


def beta_directions(model, count=MAX_DIRECTIONS, seed=54321):
    """(dirs [k, w_dim] orthonormal, sigma [k], variance ratio [k] or None).

    With a β prior: its principal axes (rows of axes / their norms), σ = the norms, and each axis' share of
    the prior's variance. Without: a fixed basis of the isotropic N(0, I), σ = 1, no ratios."""
    prior = model.beta_prior() if hasattr(model, "beta_prior") else None
    if prior is not None and np.ndim(prior[0]) == 2:
        # A mixture prior (means (K, w), axes (K, k, w)): the principal axes of its overall covariance,
        # sum_c weight_c (A_c^T A_c + (mean_c - mean)(mean_c - mean)^T), scaled by their standard deviation.
        means = np.asarray(prior[0], np.float64)
        weights = np.asarray(model.beta_prior_weights(), np.float64)
        centred = means - weights @ means
        stacked = (np.sqrt(weights)[:, None, None] * np.asarray(prior[1], np.float64)).reshape(-1, means.shape[1])
        cov = stacked.T @ stacked
        cov += (centred * weights[:, None]).T @ centred
        lam, vec = np.linalg.eigh(cov)
        order = np.argsort(lam)[::-1]
        prior = (None, (np.sqrt(np.maximum(lam[order], 0.0))[:, None] * vec[:, order].T))
    if prior is not None:
        found = _prior_directions(prior[1], count)
        if found is not None:
            return found
    a = np.random.default_rng(seed).standard_normal((model.w_dim, count))
    q, _ = np.linalg.qr(a)
    return q.T.astype(np.float32), np.ones(count, np.float32), None
