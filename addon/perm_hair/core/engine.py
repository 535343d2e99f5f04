"""From parameters to point arrays for Blender (bpy-free): the add-on's calls into perm.

A HairEngine serves one hair object. Its output has a fixed topology for given (roots, points): every root
gets a strand of `points` points, strands the model drops (bald, short) collapse onto their root, so a θ or
β change only rewrites positions. Caches: latents by parameters, roots by (count, seed), and the model's own
per-stage caches (θ unchanged -> G, F reused; β unchanged -> D reused; roots unchanged -> texel lookup).
Latents come from the caller (hair.py: the object's bases plus its sliders).
Shapes: roots [N, 3] float32 metres (Blender frame, the head's object space); positions [N * points, 3].
"""
import time

import numpy as np

from . import heads, native
from .model import get_model
from .params import HairParams

def get_head():
    """Our head (perm.Head), the model's template."""
    return heads.ours().head


def sample_roots(count, seed, head=None):
    """(positions [N, 3], normals [N, 3]) float32 on the scalp of `head` (a core.heads head; None: ours),
    deterministic in (count, seed)."""
    return (head or heads.ours()).sample_roots(int(count), int(seed))


def resample_uniform(strands, points):
    """[C, points, 3] float32 from perm.Strands of equal length (arc-length resampling in perm)."""
    perm = native.load()
    n = strands.num_strands
    if n == 0:
        return np.zeros((0, points, 3), np.float32)
    if strands.uniform_size == points:
        return np.asarray(strands.points, np.float32).reshape(n, points, 3)
    return np.asarray(perm.hair.resample(strands, points).points, np.float32).reshape(n, points, 3)


class Result:
    """positions [N*points, 3] float32, sizes [N] int, guides [G*points, 3] or None, report, ms, timings."""


class HairEngine:
    def __init__(self, head=None):
        self.head = head or heads.ours()  # where the hair grows (core.heads)
        self._roots_key = None
        self.roots = None
        self.normals = None
        self.last = None

    def set_roots(self, roots):
        """Explicit roots [N, 3] (restored from a .blend); None = sample from (count, seed) again."""
        if roots is None:
            self._roots_key = None
            return
        r = np.ascontiguousarray(roots, np.float32).reshape(-1, 3)
        if not np.isfinite(r).all() or len(r) == 0:
            raise ValueError("roots: expected finite float32 [N, 3], N > 0")
        self.roots, self.normals = r, None
        self._roots_key = ("explicit", len(r))

    def ensure_roots(self, p):
        key = (int(p.roots), int(p.root_seed))
        if self._roots_key is None or (self._roots_key[0] != "explicit" and self._roots_key != key):
            self.roots, self.normals = sample_roots(*key, head=self.head)
            self._roots_key = key
        return self.roots

    def generate(self, p, theta, beta, subset=None, guides=False):
        """Result for parameters p (points, smoothing, the model) and the latents θ [theta_ws, w_dim], β
        [beta_ws, w_dim] (hair.py derives them from the object's bases and sliders).

        subset: indices into the roots (preview while dragging); positions then cover only those strands.
        """
        p = p.validate() if isinstance(p, HairParams) else HairParams.from_dict(p)
        entry = get_model(p.model_path)
        t0 = time.perf_counter()
        roots = self.ensure_roots(p)
        use = roots if subset is None else np.ascontiguousarray(roots[subset])
        n, P = len(use), int(p.points)
        theta, beta = np.asarray(theta, np.float32), np.asarray(beta, np.float32)
        # One native call: the model's cached stages, the resampling to P points and the smoothing in C++, one
        # strand per root (dropped strands collapsed onto their roots), straight into a float32 array of this
        # result's own (no copy; its buffer comes from the model's pool of dropped arrays, so a slider drag
        # faults no fresh pages). On a user's head: evaluated on ours where its roots map to, then carried.
        pts, report = entry.model.generate_points(theta, beta, self.head.to_template(use), P, filter=True,
                                                  coeffs=int(p.smooth_k))
        self.head.carry(pts, use)
        t1 = time.perf_counter()
        r = Result()
        r.positions = pts.reshape(-1, 3)
        r.sizes = np.full(n, P, np.int32)
        r.subset = subset
        r.report = report
        r.guides = None
        if guides:  # the guide strands of the same (cached) evaluation, in the head's frame
            g = resample_uniform(entry.model.guide_strands(), P)  # of the call above: no second decode
            r.guides = self.head.to_head_frame(np.ascontiguousarray(g, np.float32).reshape(-1, 3))
        r.theta, r.beta = theta, beta
        r.ms = {"model": 1000 * (t1 - t0), "post": 1000 * (time.perf_counter() - t1)}
        r.timings = entry.model.last_timings()
        self.last = r
        return r


def preview_subset(n, fraction):
    """Every k-th strand, k = round(1 / fraction): the strands refreshed while a slider is dragged."""
    k = max(1, int(round(1.0 / max(fraction, 1e-3))))
    return np.arange(0, n, k, dtype=np.int64)


class Debouncer:
    """Coalesces slider changes: `touch()` on every change; `due(now)` says whether to regenerate now and
    whether that is a preview (changes still arriving) or the final full update (quiet for `settle` s)."""

    def __init__(self, preview_interval=0.05, settle=0.25):
        self.preview_interval = preview_interval
        self.settle = settle
        self.last_change = None
        self.last_run = 0.0
        self.pending = False

    def touch(self, now=None):
        self.last_change = time.monotonic() if now is None else now
        self.pending = True

    def due(self, now=None):
        """None (nothing to do yet), 'preview' or 'full'."""
        if not self.pending:
            return None
        now = time.monotonic() if now is None else now
        if now - self.last_change >= self.settle:
            self.pending = False
            self.last_run = now
            return "full"
        if now - self.last_run >= self.preview_interval:
            self.last_run = now
            return "preview"
        return None
