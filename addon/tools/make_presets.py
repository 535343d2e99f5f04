"""The shipped preset library: named hairstyles picked from a model's own samples by their descriptors.

    PYTHONPATH=build/python:addon /usr/bin/python3 addon/tools/make_presets.py [--model FILE] [--samples 64]
        [--out assets/presets]

Samples θ seed s at ψ 0.7 with β seed 1000 + s drawn for it (the model's β rule), measures each on 1 000 roots
(perm_hair.core.semantic.descriptors) and picks, without repeating a sample: the shortest, the longest straight,
the curliest, a long curly one, a medium straight one, a medium wavy one, the most side-parted, the fullest.
Each preset file (perm_hair.core.presets) keeps its descriptors beside the latents.
"""
import argparse
import os
import sys

import numpy as np

here = os.path.dirname(os.path.abspath(__file__))
repo = os.path.dirname(os.path.dirname(here))
sys.path.insert(0, os.path.dirname(here))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="")
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--out", default=os.path.join(repo, "assets", "presets"))
    a = ap.parse_args()
    from perm_hair.core import heads, model as core_model, presets, semantic
    entry = core_model.get_model(os.path.abspath(a.model) if a.model else "")
    m = entry.model
    roots = np.ascontiguousarray(heads.template().sample_roots(1000, 3)[0], np.float32)
    box = semantic.FaceBox(heads.template())
    rows = []
    for s in range(a.samples):
        theta = np.asarray(m.sample_theta(s, truncation=0.7), np.float32)
        beta = np.asarray(m.sample_beta(1000 + s, theta), np.float32)
        pts, _ = m.generate_points(theta, beta, roots, 32, filter=True)
        rows.append((s, theta, beta, semantic.descriptors(np.asarray(pts).reshape(len(roots), 32, 3), box)))
    D = {k: np.array([r[3][k] for r in rows]) for k in semantic.DESCRIPTORS}
    rank = {k: np.argsort(np.argsort(v)) / max(len(v) - 1, 1) for k, v in D.items()}  # 0 = least, 1 = most
    med = lambda k: np.abs(rank[k] - 0.5)  # noqa: E731
    picks = [
        ("Short", -rank["length"]),
        ("Long straight", rank["length"] - rank["curl"]),
        ("Curly", rank["curl"]),
        ("Long curly", rank["length"] + rank["curl"]),
        ("Medium straight", -med("length") - rank["curl"]),
        ("Medium wavy", -med("length") - np.abs(rank["curl"] - 0.75)),
        ("Side parted", np.abs(D["parting"]) / max(np.abs(D["parting"]).max(), 1e-9)),
        ("Full", rank["volume"]),
    ]
    used = set()
    os.makedirs(a.out, exist_ok=True)
    for name, score in picks:
        order = [int(i) for i in np.argsort(-score) if int(i) not in used]
        i = order[0]
        used.add(i)
        s, theta, beta, d = rows[i]
        describe = {"theta_seed": s, "beta_seed": 1000 + s, "psi": 0.7, "length_cm": round(100 * d["length"], 1),
                    "volume_cm": round(100 * d["volume"], 1), "curl": round(d["curl"], 3),
                    "curl_size_cm": round(100 * d["curl_size"], 1), "parting": round(d["parting"], 3)}
        path = presets.save(name, m, theta, beta, {"points": 32, "radius": 0.0001, "smooth_k": 64, "roots": 10000},
                            overwrite=True, directory=a.out, describe=describe)
        print("%-16s seed %2d  length %5.1f cm  curl %.2f  volume %4.1f cm  parting %+.2f  -> %s" % (
            name, s, describe["length_cm"], d["curl"], describe["volume_cm"], d["parting"], os.path.relpath(path, repo)))


if __name__ == "__main__":
    main()
