"""Edits on latents and strands (bpy-free).

- transfer_curls: the target keeps its θ (haircut, hence its guide strands) and takes the source's β.
- interpolate: linear in W+ (θ only, β only, or both) — W+ is where StyleGAN interpolation is meaningful.
- smooth: strand coefficients >= k dropped (freq-PCA codec truncation, PERM_REFERENCE §2); the codec is
  the model's (``model.codec``, K = 64) when it has one, else one fitted to these very strands.
"""
import numpy as np

from . import native

MODES = ("theta", "beta", "both")


def transfer_curls(theta_target, beta_target, beta_source):
    """(θ, β) of the target with the source's curls: (θ_target, β_source)."""
    bs = np.asarray(beta_source, np.float32)
    if bs.shape != np.shape(beta_target):
        raise ValueError("transfer_curls: the source's beta has shape %s, the target's %s (different models?)"
                         % (bs.shape, np.shape(beta_target)))
    return np.asarray(theta_target, np.float32), bs.copy()


def interpolate(a, b, t, mode="both"):
    """(θ, β) between a = (θ_a, β_a) and b at t in [0, 1]; mode picks what moves ('theta', 'beta', 'both')."""
    if mode not in MODES:
        raise ValueError("interpolate: mode must be one of %s, got %r" % (", ".join(MODES), mode))
    t = float(t)
    if not np.isfinite(t) or not -1.0 <= t <= 2.0:
        raise ValueError("interpolate: t must be a finite number in [-1, 2], got %r" % t)
    ta, ba = (np.asarray(x, np.float32) for x in a)
    tb, bb = (np.asarray(x, np.float32) for x in b)
    if ta.shape != tb.shape or ba.shape != bb.shape:
        raise ValueError("interpolate: the two hair objects come from models of different sizes")
    th = ta + np.float32(t) * (tb - ta) if mode in ("theta", "both") else ta.copy()
    be = ba + np.float32(t) * (bb - ba) if mode in ("beta", "both") else ba.copy()
    return th.astype(np.float32), be.astype(np.float32)


def smooth(strands_array, k, codec=None):
    """Strands [C, 100, 3] float32 with coefficients >= k dropped; k in 1..64. Roots stay where they are."""
    perm = native.load()
    a = np.ascontiguousarray(strands_array, np.float32)
    if a.ndim != 3 or a.shape[1] != perm.hair.STRAND_SAMPLES or a.shape[2] != 3:
        raise ValueError("smooth: expected strands of shape (C, %d, 3)" % perm.hair.STRAND_SAMPLES)
    k = int(k)
    if not 1 <= k <= perm.codec.MAX_COEFFS:
        raise ValueError("smooth: k must be in 1..%d, got %d" % (perm.codec.MAX_COEFFS, k))
    if codec is None:
        codec = perm.StrandCodec.fit(a, num_coeffs=min(perm.codec.MAX_COEFFS, max(k, len(a) - 1)))
    if k >= codec.num_coeffs:
        return a.copy()
    coeffs = np.asarray(codec.encode(a), np.float32)[:, :k]
    out = codec.truncate(k).decode(np.ascontiguousarray(coeffs), np.ascontiguousarray(a[:, 0]))
    return np.asarray(out.points, np.float32).reshape(a.shape)

