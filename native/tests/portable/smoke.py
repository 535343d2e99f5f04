"""The Python module's smoke path, as a user's first call makes it: load the shipped model, draw θ and β, generate
10k strands on our head, decode them again through the codec, write a hair file.

    python3 smoke.py OUT_DIR        (PYTHONPATH=<build>/python)

Writes OUT_DIR/points.npy (the generated strands' points, float32 (P, 3)), OUT_DIR/decoded.npy (the codec's
encode + decode of them), OUT_DIR/hair.data and OUT_DIR/info.json (perm.system_info()). test_portable.py runs it
natively and under qemu-x86_64 with older CPUs.
"""
import json
import os
import sys

import numpy as np

import perm


def main(out_dir):
    os.makedirs(out_dir, exist_ok=True)
    info = perm.system_info()
    model = perm.Model.load(perm.default_model_path())
    head = perm.default_head()
    positions = head.sample_roots(10000, 0)[0]
    theta, beta = model.sample(seed=1, truncation=0.7)
    out = model.generate(theta, beta, positions)
    strands = out.strands
    points = np.array(strands.points, dtype=np.float32, copy=True)
    decoded = model.codec.decode(model.codec.encode(strands), np.ascontiguousarray(points[strands.offsets[:-1]]))
    np.save(os.path.join(out_dir, "points.npy"), points)
    np.save(os.path.join(out_dir, "decoded.npy"), np.array(decoded.points, dtype=np.float32, copy=True))
    perm.io.write_hair(os.path.join(out_dir, "hair.data"), strands)
    with open(os.path.join(out_dir, "info.json"), "w") as f:
        json.dump({k: v for k, v in info.items() if k != "text"}, f)
    print(info["text"].rstrip())
    print("smoke: %d strands, %d points" % (strands.num_strands, points.shape[0]))


if __name__ == "__main__":
    main(sys.argv[1])
