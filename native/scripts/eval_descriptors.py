#!/usr/bin/env python3
"""Where precision / recall are lost: per-dimension figures from a `perm eval --json` report.

    python3 native/scripts/eval_descriptors.py EVAL.json [--k 3]

`perm eval` keeps every held-out style's and every sample's hairstyle descriptor (held_out.descriptors,
samples[i].descriptors). This script standardises them as the eval does (by the held-out mean and sd) and
prints, per ψ:
  - the samples' mean as a z-score of the held-out distribution and their sd as a share of its sd, per
    dimension (a share well below 1 is a dimension the samples collapse in);
  - precision / recall recomputed from the rows (the same k-NN rule as the eval; they must equal the report's);
  - the samples' curvature by curl-ratio band against the held-out styles' (kinky curls vs frizz);
  - precision / recall with each dimension left out (the dimension whose removal raises recall most is the
    one that costs it most).
"""
import argparse
import json
import sys

import numpy as np


def knn_radii(x, k):
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2)
    d.sort(axis=1)
    return d[:, k]  # column 0 is the point itself


def covered(q, x, r):
    """Per row of q: whether it lies in some x's k-NN ball (radius r)."""
    d = np.linalg.norm(q[:, None, :] - x[None, :, :], axis=2)
    return (d <= r[None, :]).any(axis=1)


def coverage(q, x, r):
    return float(covered(q, x, r).mean())


def precision_recall(real, fake, k):
    """Kynkäänniemi et al. 2019 on standardised rows, as perm eval computes it."""
    return coverage(fake, real, knn_radii(real, k)), coverage(real, fake, knn_radii(fake, k))


def analyse(report, k=3):
    """{"names", "held_out_mean", "held_out_sd", "psi": [{psi, precision, recall, z, sd_share, without, covered}]}.

    covered: per held-out style, the share of sample sets that cover it (recall is their mean)."""
    try:
        held = report["held_out"]["descriptors"]
        names = list(held["names"])
        real = np.asarray(held["rows"], dtype=float)
    except (KeyError, TypeError) as e:
        raise ValueError("the report has no per-style descriptors (held_out.descriptors); "
                         "it predates them: rerun perm eval --json") from e
    if real.ndim != 2 or real.shape[1] != len(names) or real.shape[0] <= k:
        raise ValueError("held_out.descriptors: %s rows for %d names, need more than k = %d"
                         % (real.shape, len(names), k))
    mean, sd = real.mean(axis=0), real.std(axis=0)
    sd[~(sd > 0)] = 1.0
    real_s = (real - mean) / sd
    out = {"names": names, "held_out_mean": mean.tolist(), "held_out_sd": sd.tolist(), "psi": []}
    for s in report["samples"]:
        fake = np.asarray(s["descriptors"]["rows"], dtype=float)
        if fake.ndim != 2 or fake.shape[1] != len(names) or fake.shape[0] <= k:
            raise ValueError("samples (psi %s): %s descriptor rows" % (s.get("psi"), fake.shape))
        fake_s = (fake - mean) / sd
        # The report scores sets of pr_set consecutive samples and averages them (older reports: one set).
        per = int(s.get("pr_set") or len(fake_s))
        sets = [fake_s[i:i + per] for i in range(0, len(fake_s) - per + 1, per)]

        def mean_pr(cols):
            prs = [precision_recall(real_s[:, cols], f[:, cols], k) for f in sets]
            return tuple(float(np.mean([x[i] for x in prs])) for i in range(2))

        p, r = mean_pr(list(range(len(names))))
        # Per held-out style: the share of sample sets whose k-NN balls cover it (their mean is the recall).
        hit = np.mean([covered(real_s, f, knn_radii(f, k)) for f in sets], axis=0)
        without = {}
        for j, n in enumerate(names):
            without[n] = mean_pr([i for i in range(len(names)) if i != j])
        out["psi"].append({"psi": s["psi"], "precision": p, "recall": r, "z": fake_s.mean(axis=0).tolist(),
                           "sd_share": fake_s.std(axis=0).tolist(), "without": without,
                           "covered": hit.tolist()})
    return out


CURL_BANDS = [(0.0, 0.08), (0.08, 0.2), (0.2, 0.35), (0.35, 1.01)]


def curl_bands(report):
    """Curvature and length by curl-ratio band:
    [{band, held_out: (count, mean curvature, mean length), psi: [(psi, count, mean curvature, mean length)]}].

    Straight samples with the data's curvature but curly ones far above it are kinky curls, not frizz. The
    residual adds its curls per point index, so a β's curls on a shorter haircut than its own come out tighter
    (curvature ~ 1/length² at the same amplitude): compare the curly bands' lengths."""
    held = report["held_out"]["descriptors"]
    names = list(held["names"])
    if not {"curl_ratio", "curvature_mean", "length_mean"} <= set(names):
        raise ValueError("the report's descriptors have no curl_ratio / curvature_mean / length_mean")
    ci, vi, li = names.index("curl_ratio"), names.index("curvature_mean"), names.index("length_mean")

    def band(rows, lo, hi):
        rows = np.asarray(rows, dtype=float)
        sel = (rows[:, ci] >= lo) & (rows[:, ci] < hi)
        if not sel.any():
            return 0, float("nan"), float("nan")
        return int(sel.sum()), float(rows[sel, vi].mean()), float(rows[sel, li].mean())

    out = []
    for lo, hi in CURL_BANDS:
        out.append({"band": (lo, hi), "held_out": band(held["rows"], lo, hi),
                    "psi": [(s["psi"],) + band(s["descriptors"]["rows"], lo, hi) for s in report["samples"]]})
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("report", help="perm eval --json output")
    ap.add_argument("--k", type=int, default=3, help="k of the k-NN radii (perm eval's --k)")
    a = ap.parse_args(argv)
    try:
        with open(a.report) as f:
            report = json.load(f)
        res = analyse(report, a.k)
    except (OSError, ValueError) as e:
        print("eval_descriptors: %s" % e, file=sys.stderr)
        return 1
    names = res["names"]
    w = max(len(n) for n in names)
    print("held-out: %d styles" % len(report["held_out"]["descriptors"]["rows"]))
    for q in res["psi"]:
        print("\npsi %.2f: precision %.3f, recall %.3f (recomputed from the rows)" % (q["psi"], q["precision"],
                                                                                   q["recall"]))
        print("  %-*s  %9s  %9s  %8s  %s" % (w, "dimension", "held mean", "held sd", "sample z", "sample sd share"
                                             "   P / R without it"))
        for j, n in enumerate(names):
            pw, rw = q["without"][n]
            print("  %-*s  %9.4g  %9.4g  %+8.2f  %8.2f          %.3f / %.3f" % (
                w, n, res["held_out_mean"][j], res["held_out_sd"][j], q["z"][j], q["sd_share"][j], pw, rw))
    print("\nby curl-ratio band: styles, mean curvature (1/m), mean length (cm)")
    print("  %-12s  %-19s  %s" % ("curl ratio", "held-out", "".join("%-21s" % ("psi %.2f" % q["psi"])
                                                                   for q in res["psi"])))
    for b in curl_bands(report):
        lo, hi = b["band"]
        cells = ["%3d: %5.0f %5.1f cm" % (c, m, 100 * ln) for _, c, m, ln in b["psi"]]
        n, m, ln = b["held_out"]
        print("  [%.2f, %.2f)  %3d: %5.0f %5.1f cm   %s" % (lo, min(hi, 1.0), n, m, 100 * ln, "   ".join(cells)))
    # Which held-out styles recall misses: those covered per band (a band the samples never reach caps recall).
    curl = np.asarray(report["held_out"]["descriptors"]["rows"], dtype=float)[:, names.index("curl_ratio")] \
        if "curl_ratio" in names else None
    if curl is not None:
        print("\nheld-out styles covered, by curl ratio (recall is the mean share covered)")
        for lo, hi in CURL_BANDS:
            sel = (curl >= lo) & (curl < hi)
            cells = ["psi %.2f: %4.1f" % (q["psi"], float(np.asarray(q["covered"])[sel].sum())) for q in res["psi"]]
            print("  [%.2f, %.2f)  %3d held out   %s" % (lo, min(hi, 1.0), int(sel.sum()), "   ".join(cells)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
