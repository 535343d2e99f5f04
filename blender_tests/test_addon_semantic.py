"""Semantic sliders in Blender: the shipped model's sliders moving what they name, the measure operator on another
model (cached, cancellable). The descriptors are tested in plain Python (addon/tests)."""
import json
import os

import bpy
import numpy as np
import pytest

ROOTS = 1500
POINTS = 32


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
