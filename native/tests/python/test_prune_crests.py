"""native/scripts/prune_crest_centres.py on the shipped model: it drops exactly the θ prior centres whose own hair
is more upright than the limit (recomputed here), keeps everything else, and refuses bad calls writing nothing."""
import importlib.util
import json
import os
import pathlib
import subprocess
import sys

import numpy as np
import pytest

import perm

SCRIPT = pathlib.Path(__file__).resolve().parents[2] / "scripts" / "prune_crest_centres.py"
ROOTS = 500


def run(perm_cli, *args):
    env = dict(os.environ, PERM_CLI=perm_cli)
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True,
                          timeout=600, env=env)


def shares(model):
    mod = load_script()
    centres = np.asarray(model.theta_prior_centres()[0], np.float32)
    roots = np.ascontiguousarray(perm.default_head().sample_roots(ROOTS, 0)[0], np.float32)
    out = []
    for k, c in enumerate(centres):
        theta = np.ascontiguousarray(c)
        o = model.generate(theta, np.asarray(model.sample_beta(1000 + k, theta), np.float32), roots, filter=True)
        out.append(mod.upright_share(np.asarray(o.strands.points, np.float32).reshape(len(o.kept), -1, 3)))
    return centres, np.array(out)


def load_script():
    spec = importlib.util.spec_from_file_location("prune", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_upright_share_counts_long_chords_steeper_than_45_degrees():
    up = load_script().upright_share
    z = np.zeros(8, np.float32)
    t = np.linspace(0, 1, 8, dtype=np.float32)
    strand = lambda dx, dz: np.stack([dx * t, z, dz * t], 1)  # noqa: E731  root at the origin, metres
    pts = np.stack([strand(0.0, 0.10),      # straight up, 10 cm: upright
                    strand(0.05, 0.06),     # 50° above horizontal, 7.8 cm: upright
                    strand(0.06, 0.05),     # 40°: not
                    strand(0.0, 0.02),      # straight up but 2 cm: too short
                    strand(0.0, -0.20)])    # hanging down: not
    assert up(pts) == pytest.approx(2 / 5)
    assert up(pts[2:]) == 0.0 and up(pts[:0]) == 0.0


def test_prune_drops_the_upright_centres_and_keeps_the_rest(perm_cli, tmp_path):
    src = perm.default_model_path()
    m = perm.Model.load(src)
    centres, up = shares(m)
    limit = float(np.sort(up)[-3]) - 1e-6  # the 3 most upright centres (ties aside) are over it
    assert limit > 0, up
    dst = tmp_path / "pruned.safetensors"
    r = run(perm_cli, src, dst, "--limit", limit, "--roots", ROOTS)
    assert r.returncode == 0, r.stderr
    p = perm.Model.load(str(dst))
    kept = np.asarray(p.theta_prior_centres()[0], np.float32)
    np.testing.assert_array_equal(kept, centres[up <= limit])
    assert len(kept) == int((up <= limit).sum()) < len(centres)
    assert p.theta_prior_centres()[1] == m.theta_prior_centres()[1]
    for a, b in zip(p.theta_prior(), m.theta_prior()):
        np.testing.assert_array_equal(a, b)
    assert p.theta_rejection() == m.theta_rejection() and p.beta_rejection() == m.beta_rejection()
    assert p.metadata["weights_dtype"] == m.metadata["weights_dtype"]
    rec = json.loads(p.metadata["training"])["theta_prior"]["crest_pruned"]
    assert rec["dropped_centres"] == [int(k) for k in np.flatnonzero(up > limit)] and rec["kept"] == len(kept)
    # The networks are the input's: the same θ, β give the same hair.
    th = np.ascontiguousarray(centres[0])
    be = np.asarray(m.sample_beta(5), np.float32)
    roots = np.ascontiguousarray(perm.default_head().sample_roots(300, 1)[0], np.float32)
    np.testing.assert_array_equal(np.asarray(m.generate(th, be, roots).strands.points),
                                  np.asarray(p.generate(th, be, roots).strands.points))


def test_prune_refuses_bad_calls_and_writes_nothing(perm_cli, tmp_path):
    src = perm.default_model_path()
    existing = tmp_path / "existing.safetensors"
    existing.write_bytes(b"keep me")
    for args, msg in [((src, src), "OUT is the input file"), ((src, existing), "exists (pass --force"),
                      ((src, tmp_path / "a.safetensors", "--limit", "1.5"), "--limit must be in [0, 1]"),
                      ((src, tmp_path / "b.safetensors", "--roots", "5"), "--roots must be in")]:
        r = run(perm_cli, *args)
        assert r.returncode != 0 and msg in r.stderr, (args, r.stderr)
    assert existing.read_bytes() == b"keep me"
    assert not (tmp_path / "a.safetensors").exists() and not (tmp_path / "b.safetensors").exists()
    plain = tmp_path / "plain.safetensors"
    m = perm.Model.load(src)
    m.set_theta_prior(None)
    m.save(str(plain))
    r = run(perm_cli, plain, tmp_path / "c.safetensors")
    assert r.returncode != 0 and "has no kernel θ prior" in r.stderr, r.stderr
