"""Semantic sliders (bpy-free): Length, Volume, Fringe, Parting side on θ; Curl amount, Curl size on β.

Each is a direction in the add-on's slider space (the principal θ / β directions, in units of their σ), found
by regressing a hairstyle descriptor of the model's own samples on the samples' slider coordinates (least
squares over `samples` draws at ψ 1, the model's own β rule): the unit vector u of the fitted gradient c, so
one step along u moves the latent by one σ-unit and the descriptor by |c| (its label: "+3.1 cm per step").
The leakage is measured, not predicted: `leak_samples` draws are moved one step along u and every descriptor's
mean change is reported in units of its spread over the samples (a clean Length slider moves Length by ~1
spread-unit... and Curl amount by ~0).

A semantic slider writes the principal sliders (value = u · sliders; setting v adds (v - u · sliders) u), so a
hair keeps one set of offsets, files and undo stay as they are, and the principal sliders show the move.

Descriptors (our head's frame, metres in, the units below out; per hairstyle, on `roots` strands):
  length   cm    mean arc length over all roots (bald roots count 0: shorter *and* sparser is "shorter")
  volume   cm    mean horizontal distance from the head's vertical axis (through its centre c) of the points
                 between the chin and the crown: how far the hair stands out around the head, not how long
  fringe   share of strands with a point in front of the forehead and eyes (the face box below)
  parting  mean sideways (x) direction of crown strands near their root: < 0 hair falls to the right side
           (-x), > 0 to the left; 0 for a middle parting or a back-combed crown
  curl     1 - mean(chord / arc) over strands longer than 2 cm: 0 straight, toward 1 coiled
  curl_size cm   1 / the median over strands (longer than 2 cm) of their mean curvature: the curls' radius
Cached per model file in memory and in the user's cache folder (``perm_hair/semantic/<key>.json``).
"""
import hashlib
import json
import os

import numpy as np

from . import heads

VERSION = 1
SLIDERS = (  # (name, latent, descriptor, unit, scale to the unit, descriptors it keeps to first order)
    ("Length", "theta", "length", "cm", 100.0, ("curl",)),
    ("Volume", "theta", "volume", "cm", 100.0, ("length",)),
    ("Fringe", "theta", "fringe", "%", 100.0, ("length",)),
    ("Parting side", "theta", "parting", "", 1.0, ("length", "volume")),
    ("Curl amount", "beta", "curl", "", 1.0, ("length", "volume")),
    ("Curl size", "beta", "curl_size", "cm", 100.0, ("length", "curl")),
)
DESCRIPTORS = ("length", "volume", "fringe", "parting", "curl", "curl_size")
_cache = {}


class SemanticSlider:
    """One semantic slider: u (k,) unit vector in σ-coordinates of its latent's principal sliders, per_step
    (descriptor units per step), leakage {descriptor: mean change per step / its spread}."""

    def __init__(self, name, latent, descriptor, unit, u, per_step, leakage):
        self.name, self.latent, self.descriptor, self.unit = name, latent, descriptor, unit
        self.u = np.asarray(u, np.float64)
        self.per_step = float(per_step)
        self.leakage = dict(leakage)

    def label(self):
        unit = (" " + self.unit) if self.unit and self.unit != "%" else self.unit
        return "%s (%+.2g%s per step)" % (self.name, self.per_step, unit)

    def value(self, sliders):
        s = np.zeros(len(self.u))
        v = np.asarray(sliders, np.float64)[: len(self.u)]
        s[: len(v)] = v
        return float(self.u @ s)

    def set_value(self, sliders, value, limit=10.0):
        """The principal sliders with this slider at `value` (the rest of them unchanged), clipped to ±limit."""
        s = np.array(sliders, np.float64)
        k = min(len(self.u), len(s))
        s[:k] += (float(value) - self.value(s)) * self.u[:k]
        return np.clip(s, -limit, limit).tolist()

    def to_dict(self):
        return {"name": self.name, "latent": self.latent, "descriptor": self.descriptor, "unit": self.unit,
                "u": [float(x) for x in self.u], "per_step": self.per_step,
                "leakage": {k: float(v) for k, v in self.leakage.items()}}

    @classmethod
    def from_dict(cls, d):
        """The slider of a to_dict() record (a cache file). ValueError naming the field for anything else."""
        if not isinstance(d, dict):
            raise ValueError("semantic slider: expected an object, got %s" % type(d).__name__)
        for key in ("name", "latent", "descriptor", "unit", "u", "per_step", "leakage"):
            if key not in d:
                raise ValueError("semantic slider: missing %r" % key)
        for key in ("name", "latent", "descriptor", "unit"):
            if not isinstance(d[key], str):
                raise ValueError("semantic slider: %s: expected a string, got %s" % (key, type(d[key]).__name__))
        name = d["name"]

        def number(v, what):
            # float() of a Python int past float's range raises OverflowError: check the type and size first
            if isinstance(v, bool) or not isinstance(v, (int, float)) or (isinstance(v, int) and abs(v) > 1e300):
                raise ValueError("semantic slider %r: %s: expected a number" % (name, what))
            if not np.isfinite(float(v)):
                raise ValueError("semantic slider %r: %s: expected a finite number" % (name, what))
            return float(v)
        u = d["u"]
        if not isinstance(u, list) or not u:
            raise ValueError("semantic slider %r: u: expected a list of numbers" % name)
        u = [number(x, "u") for x in u]
        if not isinstance(d["leakage"], dict):
            raise ValueError("semantic slider %r: leakage: expected an object" % name)
        leakage = {str(k): number(v, "leakage") for k, v in d["leakage"].items()}
        return cls(name, d["latent"], d["descriptor"], d["unit"], u, number(d["per_step"], "per_step"), leakage)


class FaceBox:
    """Our head's centre and the box in front of its forehead and eyes (template frame: +Z up, face -Y)."""

    def __init__(self, head):
        v = np.asarray(head.vertices, np.float64).reshape(-1, 3)
        lo, hi = v.min(0), v.max(0)
        self.centre = 0.5 * (lo + hi)
        half = 0.5 * (hi - lo)
        self.chin, self.top = self.centre[2] - 0.5 * half[2], hi[2]
        self.lo = np.array([self.centre[0] - 0.45 * half[0], lo[1] - 0.05, self.centre[2] - 0.15 * half[2]])
        self.hi = np.array([self.centre[0] + 0.45 * half[0], self.centre[1] - 0.55 * half[1],
                            self.centre[2] + 0.55 * half[2]])


def descriptors(points, box):
    """dict of the descriptors above (SI units: m, shares) for strands points (N, P, 3), our head's frame."""
    p = np.asarray(points, np.float64)
    seg = np.linalg.norm(np.diff(p, axis=1), axis=2)
    arc = seg.sum(1)
    root = p[:, :1]
    c = box.centre
    out = {"length": float(arc.mean())}
    band = (p[..., 2] > box.chin) & (p[..., 2] < box.top)
    radial = np.linalg.norm(p[..., :2] - c[:2], axis=2)
    out["volume"] = float(radial[band].mean()) if band.any() else 0.0
    inside = ((p >= box.lo) & (p <= box.hi)).all(2)[:, 1:].any(1)
    out["fringe"] = float(inside.mean())
    rel = root[:, 0] - c
    crown = rel[:, 2] >= np.linalg.norm(rel[:, :2], axis=1)  # elevation >= 45 degrees above the centre
    grown = arc > 0.02
    k = max(1, p.shape[1] // 10)
    d = p[:, k] - p[:, 0]
    n = np.linalg.norm(d, axis=1)
    sel = crown & grown & (n > 0)
    out["parting"] = float((d[sel, 0] / n[sel]).mean()) if sel.any() else 0.0
    if grown.any():
        chord = np.linalg.norm(p[grown, -1] - p[grown, 0], axis=1)
        out["curl"] = float(1.0 - (chord / arc[grown]).mean())
        a, b, cc = p[grown, :-2], p[grown, 1:-1], p[grown, 2:]
        ab, bc, ca = (np.linalg.norm(x, axis=2) for x in (b - a, cc - b, a - cc))
        cross = np.linalg.norm(np.cross(b - a, cc - a), axis=2)
        curv = np.where(ab * bc * ca > 1e-12, 2.0 * cross / np.maximum(ab * bc * ca, 1e-12), 0.0)
        out["curl_size"] = float(1.0 / max(np.median(curv.mean(1)), 1.0))  # at most 1 m
    else:
        out["curl"], out["curl_size"] = 0.0, 1.0
    return out


def _coords(latent, dirs, sigma):
    """σ-coordinates (k,) of a W+ latent [rows, w_dim] on directions [k, D] (D = w_dim: the row mean)."""
    x = np.asarray(latent, np.float64)
    x = x.mean(0) if dirs.shape[1] == x.shape[-1] else x.ravel()
    return (dirs @ x) / sigma


def _offset(u, dirs, sigma, shape):
    return ((np.asarray(u, np.float64) * sigma) @ dirs).reshape(-1, shape[-1])


def measure(entry, samples=96, roots=800, leak_samples=24, points=32, seed=7000, progress=None):
    """The semantic sliders of a core.model ModelEntry (list of SemanticSlider). progress(fraction, text) ->
    False cancels (RuntimeError)."""
    model = entry.model
    head = heads.template()
    box = FaceBox(head)
    r, _ = head.sample_roots(int(roots), 3)[:2]
    r = np.ascontiguousarray(r, np.float32)
    td, ts = np.asarray(entry.theta_dirs, np.float64), np.asarray(entry.theta_sigma, np.float64)
    bd, bs = np.asarray(entry.beta_dirs, np.float64), np.asarray(entry.beta_sigma, np.float64)
    total = samples + leak_samples * len(SLIDERS)
    done = [0]

    def step(text):
        done[0] += 1
        if progress is not None and progress(done[0] / total, text) is False:
            raise RuntimeError("semantic sliders: cancelled")

    def describe(theta, beta):
        pts, _ = model.generate_points(np.asarray(theta, np.float32), np.asarray(beta, np.float32), r, points,
                                       filter=True)
        return descriptors(np.asarray(pts).reshape(len(r), points, 3), box)

    thetas, betas, rows = [], [], []
    for i in range(samples):
        theta = np.asarray(model.sample_theta(seed + i, truncation=1.0), np.float32)
        beta = np.asarray(model.sample_beta(seed + i, theta) if entry.beta_rule else model.sample_beta(seed + i),
                          np.float32)
        thetas.append(theta)
        betas.append(beta)
        rows.append(describe(theta, beta))
        step("sample %d/%d" % (i + 1, samples))
    D = {k: np.array([row[k] for row in rows]) for k in DESCRIPTORS}
    spread = {k: float(max(D[k].std(), 1e-9)) for k in DESCRIPTORS}
    X = {"theta": np.array([_coords(t, td, ts) for t in thetas]), "beta": np.array([_coords(b, bd, bs) for b in betas])}
    # Gradients of every descriptor (in units of its spread) on each latent's σ-coordinates, by least squares
    # (a small ridge); each slider's direction is the least-norm move that changes its own descriptor and keeps
    # the others, to first order (the pseudo-inverse of the gradient matrix), normalised to one σ-unit.
    grads = {}
    for latent, x in X.items():
        A = np.concatenate([np.ones((len(x), 1)), x - x.mean(0)], 1)
        ridge = 1e-3 * len(x) * np.eye(A.shape[1])
        ridge[0, 0] = 0.0
        Y = np.stack([D[k] / spread[k] for k in DESCRIPTORS], 1)
        grads[latent] = np.linalg.solve(A.T @ A + ridge, A.T @ Y)[1:].T  # (descriptors, k)
    out = []
    for name, latent, key, unit, scale, keep in SLIDERS:
        C = grads[latent][[DESCRIPTORS.index(k) for k in (key,) + keep]]
        target = np.zeros(len(C))
        target[0] = 1.0
        u = np.linalg.pinv(C, rcond=1e-3) @ target
        norm = float(np.linalg.norm(u))
        u = u / norm if norm > 0 else np.eye(C.shape[1])[0]
        # Measured: leak_samples draws moved one step along u.
        dirs, sig = (td, ts) if latent == "theta" else (bd, bs)
        delta = {k: [] for k in DESCRIPTORS}
        for j in range(leak_samples):
            theta, beta = thetas[j], betas[j]
            if latent == "theta":
                moved = describe((theta + _offset(u, dirs, sig, theta.shape)).astype(np.float32), beta)
            else:
                moved = describe(theta, (beta + _offset(u, dirs, sig, beta.shape)).astype(np.float32))
            for k in DESCRIPTORS:
                delta[k].append(moved[k] - rows[j][k])
            step("%s step %d/%d" % (name, j + 1, leak_samples))
        mean_delta = {k: float(np.mean(v)) for k, v in delta.items()}
        leakage = {k: mean_delta[k] / spread[k] for k in DESCRIPTORS}
        out.append(SemanticSlider(name, latent, key, unit, u, mean_delta[key] * scale, leakage))
    return out


def model_key(entry):
    """A key of the model file's contents (its path and size and mtime for speed; the random model by name)."""
    path = entry.key
    if os.path.isfile(path):
        st = os.stat(path)
        raw = "%s|%d|%d" % (os.path.abspath(path), st.st_size, int(st.st_mtime))
    else:
        raw = str(path)
    return hashlib.sha256(("v%d|" % VERSION + raw).encode()).hexdigest()[:24]


def cache_dir():
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "perm_hair", "semantic")


def _shipped_path(entry):
    """assets/models/<model>.semantic.json beside a shipped model file."""
    path = entry.key
    return os.path.splitext(path)[0] + ".semantic.json" if os.path.isfile(path) else None


def _parse(d, entry):
    if not isinstance(d, dict):
        raise ValueError("semantic sliders: expected a JSON object, got %s" % type(d).__name__)
    if d.get("version") != VERSION:
        raise ValueError("semantic sliders: version %r, expected %d" % (d.get("version"), VERSION))
    if not isinstance(d.get("sliders"), list):
        raise ValueError("semantic sliders: 'sliders': expected a list")
    sliders = [SemanticSlider.from_dict(s) for s in d["sliders"]]
    k = {"theta": len(entry.theta_dirs), "beta": len(entry.beta_dirs)}
    for s in sliders:
        if s.latent not in k or len(s.u) != k[s.latent] or not np.isfinite(s.u).all():
            raise ValueError("semantic sliders: %r does not fit this model's %s directions" % (s.name, s.latent))
    return sliders


def cached(entry):
    """The semantic sliders of a model when measured before (memory, the file shipped beside the model, the user
    cache), else None."""
    key = model_key(entry)
    if key in _cache:
        return _cache[key]
    for path in (_shipped_path(entry), os.path.join(cache_dir(), key + ".json")):
        if path and os.path.isfile(path):
            try:
                with open(path) as f:
                    d = json.load(f)
                if isinstance(d, dict) and d.get("model_sha256") and d["model_sha256"] != _file_sha(entry.key):
                    continue  # written for another model file of that name
                _cache[key] = _parse(d, entry)
                return _cache[key]
            except (OSError, ValueError, KeyError, TypeError, RecursionError) as err:  # RecursionError: deep JSON
                print("Perm Hair: ignoring semantic sliders in %s: %s" % (path, err))
    return None


def _file_sha(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def to_json(entry, sliders, **settings):
    d = {"version": VERSION, "model": os.path.basename(entry.key), "settings": settings,
         "sliders": [s.to_dict() for s in sliders]}
    if os.path.isfile(entry.key):
        d["model_sha256"] = _file_sha(entry.key)
    return d


def store(entry, sliders, path=None, **settings):
    """Keep the measured sliders in memory and write them (the user cache, or `path`); a write failure only
    costs a new measurement next session."""
    key = model_key(entry)
    _cache[key] = sliders
    path = path or os.path.join(cache_dir(), key + ".json")
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        from . import native
        native.require().io.write_text_atomic(path, json.dumps(to_json(entry, sliders, **settings), indent=1))
    except (OSError, RuntimeError) as err:
        print("Perm Hair: could not cache the semantic sliders in %s: %s" % (path, err))
    return path


def get(entry, **options):
    """Cached sliders, or measured now (seconds) and stored."""
    found = cached(entry)
    if found is None:
        found = measure(entry, **options)
        store(entry, found, **{k: v for k, v in options.items() if k != "progress"})
    return found
