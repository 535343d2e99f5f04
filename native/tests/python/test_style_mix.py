"""addon/tools/style_mix.py: the groom engine's parameter interpolation behind its interpolation sheet."""
import json
import pathlib
import sys

import numpy as np
import pytest

import perm

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[3] / "addon" / "tools"))
from style_mix import mix_styles  # noqa: E402


def styles():
    a = perm.groom.sample_style(perm.groom.held_out_seed(0))
    b = perm.groom.sample_style(perm.groom.held_out_seed(1))
    return a, b


def test_mixing_lerps_quantities_switches_choices_and_keeps_the_other_part():
    a, b = styles()
    ja, jb = json.loads(a), json.loads(b)
    for part, other in (("global", "local"), ("local", "global")):
        assert json.loads(mix_styles(a, b, 0.0, part)) == ja
        for t in (0.25, 0.75):
            m = json.loads(mix_styles(a, b, t, part))
            assert m[other] == ja[other] and m["family"] == ja["family"] and m["seed"] == ja["seed"]
            for k, x in ja[part].items():
                y = jb[part][k]
                if isinstance(x, float) or isinstance(y, float):
                    assert m[part][k] == pytest.approx((1 - t) * x + t * y)
                else:
                    assert m[part][k] == (x if t < 0.5 else y), k
        m1 = json.loads(mix_styles(a, b, 1.0, part))
        assert m1[part] == pytest.approx(jb[part]) and m1[other] == ja[other]


def test_mixed_styles_grow_and_move_from_one_style_toward_the_other():
    a, b = styles()
    env = perm.groom.GroomEnvironment(perm.default_head())
    roots, normals = perm.default_head().sample_roots(400, seed=0)[:2]

    def mean_length(style):
        strands, has_hair = env.grow(style, roots, normals, points=32)
        p = np.asarray(strands.points, np.float32).reshape(len(roots), 32, 3)[np.asarray(has_hair) > 0]
        return float(np.linalg.norm(np.diff(p, axis=1), axis=2).sum(axis=1).mean())

    la, lb = mean_length(a), mean_length(mix_styles(a, b, 1.0, "global"))
    lm = mean_length(mix_styles(a, b, 0.5, "global"))
    assert abs(la - lb) > 0.01, (la, lb)  # the two haircuts differ in length
    assert min(la, lb) - 0.01 < lm < max(la, lb) + 0.01, (la, lm, lb)


def test_bad_arguments_are_named():
    a, b = styles()
    with pytest.raises(ValueError, match="part must be one of"):
        mix_styles(a, b, 0.5, "curls")
    with pytest.raises(ValueError, match=r"t must be in \[0, 1\]"):
        mix_styles(a, b, 1.5, "local")
    with pytest.raises(ValueError, match="has no 'local' parameters"):
        mix_styles(a, json.dumps({"global": {}}), 0.5, "local")
