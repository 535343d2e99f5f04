"""First use of a UserHead's SDF grid (what the add-on pays on the first growth on a user head): our head with
every triangle split in four (120 000 triangles), turned 40 degrees, Y-up, in cm; prints the seconds of
UserHead.fit and of the first carry_strands (which builds the grid) in this fresh process.

    PYTHONPATH=build/python PERM_ASSETS_DIR=assets python3 native/bench/user_head_sdf_first_use.py
"""
import time
import numpy as np
import perm

h = perm.default_head()
V = np.asarray(h.vertices, np.float32).reshape(-1, 3)
F = np.asarray(h.faces, np.int64).reshape(-1, 3)
# split every triangle in four at its edge midpoints
edges = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
uniq, inv = np.unique(edges, axis=0, return_inverse=True)
inv = inv.reshape(-1)
mid = (V[uniq[:, 0]] + V[uniq[:, 1]]) / 2
nf = len(F)
ab, bc, ca = inv[:nf] + len(V), inv[nf:2 * nf] + len(V), inv[2 * nf:] + len(V)
V2 = np.concatenate([V, mid]).astype(np.float32)
F2 = np.concatenate([np.stack([F[:, 0], ab, ca], 1), np.stack([ab, F[:, 1], bc], 1),
                     np.stack([ca, bc, F[:, 2]], 1), np.stack([ab, bc, ca], 1)]).astype(np.int32)
a = np.radians(40)
R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]], np.float32)
P = V2 @ R.T
U = np.ascontiguousarray(np.stack([P[:, 0], P[:, 2], -P[:, 1]], 1) * 100, np.float32)
t0 = time.time()
uh = perm.UserHead.fit(U, F2, h)
t1 = time.time()
roots, normals = uh.sample_roots(1, 0)
pts = np.repeat(roots[:, None, :], 4, axis=1).astype(np.float32) + np.float32(1.0) * np.arange(4, dtype=np.float32)[None, :, None] * normals[:, None, :]
t2 = time.time()
uh.carry_strands(pts, roots)
t3 = time.time()
uh.carry_strands(pts, roots)
t4 = time.time()
print(f"user head {len(F2)} triangles (cm, Y-up): fit {t1 - t0:.2f} s, first carry_strands (builds the SDF grid) {t3 - t2:.3f} s, second {t4 - t3:.4f} s")
