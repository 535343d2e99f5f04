"""A stand-in with perm.Model's interface (docs: model_api), used only while the native module has no Model.

Deterministic and cheap: the haircut (θ) sets each strand's length and sweep, the curls (β) their amplitude
and frequency; guide strands depend on θ only, as in Perm. Units: metres, Blender frame. numpy only.
"""
import numpy as np

POINTS = 100


class _Out:
    pass


class FakeModel:
    """Same call signatures as perm.Model (load/random/map/sample_*/generate/last_timings)."""

    def __init__(self, seed=0, name="fake"):
        rng = np.random.default_rng(seed)
        self.w_dim, self.z_dim, self.theta_ws, self.beta_ws = 512, 512, 8, 6
        self.guide_resolution, self.texture_resolution = 8, 64
        self._mix = (rng.normal(size=(self.z_dim, self.w_dim)) / np.sqrt(self.z_dim)).astype(np.float32)
        self._scale = np.linspace(2.0, 0.2, self.w_dim).astype(np.float32)  # anisotropic W: PCA has structure
        self._avg = (0.1 * rng.normal(size=self.w_dim)).astype(np.float32)
        self._a = rng.normal(size=(4, self.w_dim)).astype(np.float32) / np.sqrt(self.w_dim)
        self._b = rng.normal(size=(3, self.w_dim)).astype(np.float32) / np.sqrt(self.w_dim)
        self.name = name
        self.config = {"name": name, "fake": True}
        self.metadata = {"frame": "blender"}
        self._timings = {}

    @classmethod
    def random(cls, config="compact", seed=0, head_dir=None):
        return cls(seed, "fake-" + config)

    @classmethod
    def load(cls, path, head_dir=None):
        raise RuntimeError("%s: the fake model loads no files (the native perm.Model is missing)" % path)

    def map(self, z):
        z = np.asarray(z, np.float32).reshape(-1, self.z_dim)
        return (np.tanh(z @ self._mix) * self._scale + self._avg).astype(np.float32)

    def theta_avg(self):
        return np.tile(self._avg, (self.theta_ws, 1))

    def beta_avg(self):
        return np.zeros((self.beta_ws, self.w_dim), np.float32)

    def sample_theta(self, seed, truncation=1.0):
        z = np.random.default_rng(int(seed)).normal(size=(1, self.z_dim)).astype(np.float32)
        w = self.map(z)[0]
        w = self._avg + np.float32(truncation) * (w - self._avg)
        return np.tile(w, (self.theta_ws, 1)).astype(np.float32)

    def sample_beta(self, seed, theta=None):  # theta: the real model's rejection rule; none here
        w = np.random.default_rng(int(seed) + 1000003).normal(size=self.w_dim).astype(np.float32)
        return np.tile(w, (self.beta_ws, 1))

    def sample(self, seed, truncation=1.0, shared_draw=False):
        return self.sample_theta(seed, truncation), self.sample_beta(seed)

    def _w(self, x, rows, name):
        x = np.asarray(x, np.float32)
        if x.ndim == 1:
            x = np.tile(x, (rows, 1))
        if x.shape != (rows, self.w_dim) or not np.isfinite(x).all():
            raise ValueError("%s: expected finite float32 [%d, %d] or [%d]" % (name, rows, self.w_dim, self.w_dim))
        return x

    def _strands(self, theta, beta, roots):
        t = self._a @ theta.mean(0)  # 4 haircut numbers
        length = 0.12 + 0.08 * np.tanh(t[0])
        sweep = 0.5 * np.tanh(t[1])
        n = len(roots)
        s = np.linspace(0.0, 1.0, POINTS, dtype=np.float32)
        out = np.broadcast_to(roots[:, None, :], (n, POINTS, 3)).copy()
        centre = np.array([0.0, -0.01, 0.0], np.float32)
        d = roots - centre
        d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-6)
        g = np.array([sweep, 0.0, -1.0], np.float32)
        g /= np.linalg.norm(g)
        dirs = 0.35 * d[:, None, :] * (1 - s[None, :, None]) + g[None, None, :] * s[None, :, None]
        out += np.float32(length) * np.cumsum(dirs, 1) / POINTS
        if beta is not None:
            c = self._b @ beta.mean(0)
            amp = 0.01 * (1 + np.tanh(c[0]))
            freq = 6 + 3 * np.tanh(c[1])
            # each strand its own phase (from its root), as real curls have
            phase = (np.float32(1e3) * (roots[:, 0] * 7.1 + roots[:, 1] * 3.3 + roots[:, 2] * 5.7)) % 6.283
            ph = np.float32(6.283) * s[None] * freq + phase[:, None]
            out[:, :, 0] += amp * np.sin(ph) * s[None]
            out[:, :, 1] += amp * np.cos(ph) * s[None]
        out[:, 0] = roots
        return out.astype(np.float32)

    def generate(self, theta, beta, roots, filter=True):
        import perm

        theta = self._w(theta, self.theta_ws, "theta")
        beta = self._w(beta, self.beta_ws, "beta")
        roots = np.asarray(roots, np.float32)
        if roots.ndim != 2 or roots.shape[1] != 3 or not np.isfinite(roots).all():
            raise ValueError("roots: expected finite float32 [N, 3]")
        pts = self._strands(theta, beta, roots)
        kept = np.arange(len(roots), dtype=np.int32)
        if filter:  # "bald" roots: a band the haircut's third number decides
            bald = roots[:, 2] < -0.02 + 0.01 * np.tanh(self._a[2] @ theta.mean(0))
            kept = kept[~bald]
        out = _Out()
        out.strands = perm.Strands.from_array(np.ascontiguousarray(pts[kept]))
        out.kept = kept
        g = np.stack(np.meshgrid(np.linspace(-0.06, 0.06, self.guide_resolution),
                                 np.linspace(-0.08, 0.06, self.guide_resolution)), -1).reshape(-1, 2)
        groots = np.concatenate([g, np.full((len(g), 1), 0.1)], 1).astype(np.float32)
        out.guide_strands = perm.Strands.from_array(self._strands(theta, None, groots))
        out.texture = np.zeros((64, self.texture_resolution, self.texture_resolution), np.float32)
        out.mask = np.ones((1, self.guide_resolution, self.guide_resolution), np.float32)
        out.report = {"roots": len(roots), "kept": len(kept), "bald": len(roots) - len(kept), "short": 0}
        self._timings = {"guide": 0.0, "superres": 0.0, "residual": 0.0, "sample_decode": 0.0}
        return out

    @property
    def codec(self):
        """A freq-PCA codec (K = 64) fitted to this model's own strands over a few seeds (shape first, curls
        in the high coefficients, like the real model's codec)."""
        if getattr(self, "_codec", None) is None:
            import perm
            rng = np.random.default_rng(7)
            d = rng.normal(size=(800, 3))
            d[:, 2] = np.abs(d[:, 2])
            roots = (0.09 * d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
            batches = [self._strands(self.sample_theta(t), self.sample_beta(b), roots) for t in range(3) for b in range(2)]
            self._codec = perm.StrandCodec.fit(np.concatenate(batches))
        return self._codec

    def last_timings(self):
        return dict(self._timings)
