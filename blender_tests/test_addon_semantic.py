"""Semantic sliders: descriptors on closed-form strands, the shipped model's sliders moving what they name, the
measure operator on another model (cached, cancellable)."""
import json
import os

import bpy
import numpy as np
import pytest

ROOTS = 1500
POINTS = 32


def _box():
    from perm_hair.core import heads, semantic
    return semantic.FaceBox(heads.template())


def _strands(kind, n=200, P=64, length=0.3, radius=0.01, period=0.04):
    """Strands hanging from roots on a ring over the head's crown: straight, or helices of a radius and period."""
    from perm_hair.core import heads
    box = _box()
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    roots = box.centre + np.stack([0.06 * np.cos(a), 0.06 * np.sin(a), np.full(n, 0.11)], 1)
    s = np.linspace(0, 1, P)
    pts = np.repeat(roots[:, None], P, 1).copy()
    if kind == "straight":
        pts[..., 2] -= length * s
    else:  # a helix about the vertical through the root: arc length = turns * sqrt((2 pi r)^2 + period^2)
        turns = length / np.hypot(2 * np.pi * radius, period)
        t = 2 * np.pi * turns * s
        pts[..., 0] += radius * (np.cos(t) - 1)
        pts[..., 1] += radius * np.sin(t)
        pts[..., 2] -= period * turns * s
    del heads
    return pts


def test_descriptors_read_length_curl_and_curl_size_off_closed_form_strands(addon):
    from perm_hair.core import semantic
    box = _box()
    straight = semantic.descriptors(_strands("straight"), box)
    assert straight["length"] == pytest.approx(0.3, rel=1e-6)
    assert straight["curl"] == pytest.approx(0.0, abs=1e-9) and straight["curl_size"] == pytest.approx(1.0)
    assert straight["parting"] == pytest.approx(0.0, abs=1e-9)  # straight down: no sideways fall
    coil = semantic.descriptors(_strands("helix", radius=0.01, period=0.04), box)
    # A helix of radius r, pitch p has curvature r / (r^2 + (p / 2 pi)^2): radius of curvature 1.16 cm here.
    expect = (0.01 ** 2 + (0.04 / (2 * np.pi)) ** 2) / 0.01
    assert coil["curl_size"] == pytest.approx(expect, rel=0.03)
    assert coil["length"] == pytest.approx(0.3, rel=0.01) and 0.3 < coil["curl"] < 1.0
    wide = semantic.descriptors(_strands("helix", radius=0.02, period=0.04), box)
    assert wide["curl_size"] > coil["curl_size"] and wide["volume"] > coil["volume"]
    # Side-swept crown strands: to +x -> parting > 0.
    swept = _strands("straight")
    swept[:, 1:, 0] += 0.05 * np.linspace(0, 1, swept.shape[1] - 1)
    assert semantic.descriptors(swept, box)["parting"] > 0.1


def _mean_length(obj):
    from perm_hair import curves
    p = curves.get_positions(obj).reshape(-1, POINTS, 3)
    return float(np.linalg.norm(np.diff(p, axis=1), axis=2).sum(1).mean())


def test_the_shipped_models_length_slider_lengthens_the_hair_and_writes_the_principal_sliders(addon):
    from perm_hair import api, props
    obj = api.generate(seed_theta=4, seed_beta=2, roots=ROOTS, points=POINTS)
    s = obj.perm_hair_settings
    sem = props.semantic_of(s)
    assert sem is not None, "the shipped model must come with its semantic sliders"
    assert [x.name for x in sem] == ["Length", "Volume", "Fringe", "Parting side", "Curl amount", "Curl size"]
    length = sem[0]
    assert length.per_step > 1.0 and length.unit == "cm"  # the shipped model's Length moves centimetres
    assert s.semantic_0 == pytest.approx(0.0, abs=1e-6)
    before = _mean_length(obj)
    s.semantic_0 = 1.5  # background mode: applied at once
    np.testing.assert_allclose(list(s.theta_sliders)[: len(length.u)], 1.5 * length.u, atol=1e-5)
    assert s.semantic_0 == pytest.approx(1.5, abs=1e-5)
    after = _mean_length(obj)
    assert after - before > 0.3 * 1.5 * length.per_step / 100, (before, after)
    # Another semantic slider leaves Length's value where it is only as far as their directions are orthogonal;
    # its own value is what was set.
    s.semantic_4 = -1.0  # Curl amount: on β
    assert s.semantic_4 == pytest.approx(-1.0, abs=1e-5) and s.semantic_0 == pytest.approx(1.5, abs=1e-5)
    assert any(abs(x) > 1e-3 for x in s.beta_sliders)


def test_measure_semantic_sliders_on_another_model_caches_them_and_a_cancel_leaves_none(addon, tmp_path,
                                                                                       monkeypatch):
    import perm
    from perm_hair import api, props
    from perm_hair.core import semantic
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    semantic._cache.clear()
    path = str(tmp_path / "tiny.safetensors")
    perm.Model.random("tiny", seed=5).save(path)
    obj = api.generate(roots=1000, points=12, model_path=path)
    bpy.context.view_layer.objects.active = obj
    assert props.semantic_of(obj.perm_hair_settings) is None
    assert bpy.ops.perm.measure_semantic(samples=24, leak_samples=4, cancel_after=3) == {"CANCELLED"}
    assert props.semantic_of(obj.perm_hair_settings) is None
    assert not os.path.isdir(os.path.join(str(tmp_path), "cache", "perm_hair", "semantic"))
    assert bpy.ops.perm.measure_semantic(samples=24, leak_samples=4) == {"FINISHED"}
    sem = props.semantic_of(obj.perm_hair_settings)
    assert sem is not None and len(sem) == 6
    files = os.listdir(os.path.join(str(tmp_path), "cache", "perm_hair", "semantic"))
    assert len(files) == 1
    with open(os.path.join(str(tmp_path), "cache", "perm_hair", "semantic", files[0])) as f:
        d = json.load(f)
    assert d["version"] == semantic.VERSION and len(d["sliders"]) == 6 and d["settings"]["samples"] == 24
    semantic._cache.clear()  # read back from the disk cache
    again = props.semantic_of(obj.perm_hair_settings)
    np.testing.assert_allclose(again[0].u, sem[0].u)
