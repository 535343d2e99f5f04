#!/usr/bin/env python3
"""Leave out of a kernel θ prior the centres whose own hair stands up from the crown:

    python3 native/scripts/prune_crest_centres.py IN OUT [--limit 0.05] [--roots 3000] [--force]

For each centre, θ = the centre itself and β is drawn for it (`sample_beta(1000 + k, θ)`: the model's β rule),
the hair is grown at `--roots` roots of our head, and the share of upright strands is measured as `perm eval`
counts them (chord more than 45° above horizontal and longer than 3 cm). Centres above `--limit` are dropped;
the prior's mean, axes and bandwidth, both rejection rules and every network stay. Why: the shipped G lifts the
groom engine's afros (lift 0.75-0.95) without the tight curls that hold the lift, so they grow as straight
crests (docs/history/LOG.md). The dropped centres and the limit go to OUT's training metadata
(`theta_prior.crest_pruned`). OUT keeps IN's weight storage: an F16 model is written through
`perm model convert --weights f16` ($PERM_CLI, else build/bin/perm), exact for weights that were F16 already.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np


def upright_share(points):
    """Share of strands [N, P, 3] (metres, +Z up) whose chord is > 3 cm long and > 45° above horizontal."""
    if len(points) == 0:
        return 0.0
    chord = points[:, -1] - points[:, 0]
    length = np.linalg.norm(chord, axis=1)
    return float(((length > 0.03) & (chord[:, 2] > np.sin(np.radians(45.0)) * length)).mean())


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("model")
    ap.add_argument("out")
    ap.add_argument("--limit", type=float, default=0.05, help="largest upright share a kept centre may have")
    ap.add_argument("--roots", type=int, default=3000)
    ap.add_argument("--force", action="store_true", help="replace OUT if it exists")
    a = ap.parse_args()
    import perm
    if not (0.0 <= a.limit <= 1.0):
        sys.exit("prune_crest_centres: --limit must be in [0, 1], got %g" % a.limit)
    if not (100 <= a.roots <= 100000):
        sys.exit("prune_crest_centres: --roots must be in [100, 100000], got %d" % a.roots)
    if os.path.abspath(a.model) == os.path.abspath(a.out):
        sys.exit("prune_crest_centres: OUT is the input file; write to a new file")
    if os.path.exists(a.out) and not a.force:
        sys.exit("prune_crest_centres: %s exists (pass --force to replace it)" % a.out)
    m = perm.Model.load(a.model)
    kernel = m.theta_prior_centres()
    if kernel is None:
        sys.exit("prune_crest_centres: %s has no kernel θ prior (perm model fit-theta-prior --bandwidth)" % a.model)
    centres, bandwidth = np.asarray(kernel[0], np.float32), float(kernel[1])
    mean, axes = m.theta_prior()
    roots = np.ascontiguousarray(perm.default_head().sample_roots(a.roots, 0)[0], np.float32)
    shares = []
    for k, c in enumerate(centres):
        theta = np.ascontiguousarray(c)
        beta = np.asarray(m.sample_beta(1000 + k, theta), np.float32)
        out = m.generate(theta, beta, roots, filter=True)
        shares.append(upright_share(np.asarray(out.strands.points, np.float32).reshape(len(out.kept), -1, 3)))
    keep = [k for k, s in enumerate(shares) if s <= a.limit]
    dropped = [k for k, s in enumerate(shares) if s > a.limit]
    if len(keep) < 2:
        sys.exit("prune_crest_centres: only %d of %d centres are at most %g upright" % (len(keep), len(centres), a.limit))
    theta_rule, beta_rule = m.theta_rejection(), m.beta_rejection()
    m.set_theta_prior(np.asarray(mean), np.asarray(axes), space=m.theta_prior_space(),
                      centres=np.ascontiguousarray(centres[keep]), bandwidth=bandwidth)
    if m.theta_rejection() != theta_rule or m.beta_rejection() != beta_rule:
        sys.exit("prune_crest_centres: setting the prior changed a rejection rule")  # the rules must stay
    meta = dict(m.metadata)
    training = json.loads(meta.get("training") or "{}")
    training.setdefault("theta_prior", {})["crest_pruned"] = {
        "upright_limit": a.limit, "roots": a.roots, "kept": len(keep),
        "dropped_centres": dropped, "dropped_upright": [round(shares[k], 4) for k in dropped]}
    if meta.get("weights_dtype") == "F16":  # Model.save writes F32: narrow again (exact, the values were F16)
        cli = os.environ.get("PERM_CLI") or os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..",
                                                          "build", "bin", "perm")
        with tempfile.TemporaryDirectory() as tmp:
            wide = os.path.join(tmp, "f32.safetensors")
            m.save(wide, {"training": json.dumps(training)})
            r = subprocess.run([cli, "model", "convert", wide, a.out, "--weights", "f16", "--force"],
                               capture_output=True, text=True)
            if r.returncode != 0:
                sys.exit("prune_crest_centres: perm model convert failed: " + r.stderr.strip())
    else:
        m.save(a.out, {"training": json.dumps(training)})
    print("%s: kept %d of %d θ prior centres; dropped %s" % (
        a.out, len(keep), len(centres), ", ".join("%d (%.0f %% upright)" % (k, 100 * shares[k]) for k in dropped) or "none"))


if __name__ == "__main__":
    main()
