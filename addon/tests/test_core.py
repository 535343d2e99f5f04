"""The add-on's bpy-free core (addon/perm_hair/core) in plain Python, outside Blender: debouncing, parameter
validation, directions, latent edits."""
import numpy as np
import pytest


def test_debouncer_previews_while_dragging_then_one_full_update():
    from perm_hair.core.engine import Debouncer
    d = Debouncer(preview_interval=0.05, settle=0.25)
    assert d.due(0.0) is None
    d.touch(1.00)
    assert d.due(1.00) == "preview"      # first change: immediate preview
    d.touch(1.02)
    assert d.due(1.03) is None            # too soon for another preview
    d.touch(1.06)
    assert d.due(1.07) == "preview"
    assert d.due(1.20) == "preview"       # still dragging (last change 0.14 s ago)
    assert d.due(1.32) == "full"          # quiet for 0.26 s
    assert d.due(1.50) is None            # nothing pending


def test_preview_subset_fraction():
    from perm_hair.core.engine import preview_subset
    s = preview_subset(10000, 0.25)
    assert len(s) == 2500 and s[0] == 0 and s[1] == 4
    assert len(preview_subset(10000, 1.0)) == 10000


def test_params_validation_names_the_field():
    from perm_hair.core.params import HairParams
    HairParams().validate()
    for field, value in (("roots", 10), ("roots", 200000), ("points", 1), ("truncation", float("inf")),
                         ("seed_theta", -1), ("seed_beta", 1.5), ("radius", 0.0), ("smooth_k", 65),
                         ("theta_sliders", [float("nan")]), ("beta_sliders", [0.0] * 17), ("beta_rule", "yes"),
                         ("show_guides", 1)):
        p = HairParams()
        setattr(p, field, value)
        with pytest.raises(ValueError, match="parameter " + field):
            p.validate()
    with pytest.raises(ValueError, match="unknown field"):
        HairParams.from_dict({"roots": 1000, "colour": 3})
    d = HairParams(seed_theta=4, theta_sliders=[0.5] * 16).to_dict()
    assert HairParams.from_dict(d) == HairParams(seed_theta=4, theta_sliders=[0.5] * 16)


def test_theta_directions_are_principal_directions_of_w():
    from perm_hair.core import model
    entry = model.get_model("")
    d, sigma, var = entry.theta_dirs, entry.theta_sigma, entry.theta_var
    np.testing.assert_allclose(d @ d.T, np.eye(len(d)), atol=1e-4)
    assert (np.diff(sigma) <= 1e-6).all() and var.sum() <= 1.0 + 1e-6
    prior = entry.model.theta_prior() if hasattr(entry.model, "theta_prior") else None
    if prior is not None and entry.model.theta_prior_space() != "z":
        # The model draws θ from a θ prior in W (the shipped one: kernels at inverted training styles), so the
        # sliders follow its spread: the centres' principal directions (a kernel prior's axes are exactly
        # those), or fresh draws along the Gaussian's axes.
        a = np.asarray(prior[1], np.float64).reshape(len(prior[1]), -1)
        np.testing.assert_allclose(abs(d[0] @ a[0]) / np.linalg.norm(a[0]), 1.0, atol=1e-4)
        kernels = entry.model.theta_prior_centres()
        if kernels is not None:
            w = np.asarray(kernels[0], np.float64).reshape(len(kernels[0]), -1)
            w -= w.mean(0)
            w *= np.sqrt(len(w) / (len(w) - 1.0))  # the axes are the sample covariance's (n - 1)
        else:
            w = np.random.default_rng(99).standard_normal((2048, len(a))) @ a
    else:
        # Fresh samples of W through the mapping.
        z = np.random.default_rng(99).standard_normal((2048, getattr(entry.model, "z_dim", entry.model.w_dim)))
        w = np.asarray(entry.model.map(z.astype(np.float32)), np.float64)
        w -= w.mean(0)
    # Their variance along d_0 beats any other direction we try, and matches sigma_0.
    v0 = np.var(w @ d[0])
    assert v0 == pytest.approx(sigma[0] ** 2, rel=0.15)
    rnd = np.random.default_rng(1).standard_normal((20, w.shape[1]))
    rnd /= np.linalg.norm(rnd, axis=1, keepdims=True)
    assert v0 > np.var(w @ rnd.T, axis=0).max()
    b = entry.beta_dirs
    np.testing.assert_allclose(b @ b.T, np.eye(len(b)), atol=1e-5)
    prior = entry.model.beta_prior() if hasattr(entry.model, "beta_prior") else None
    if prior is not None:
        # β's "Curl" directions are the prior's principal axes: sampled β vary along b_0 by sigma_0.
        assert (np.diff(entry.beta_sigma) <= 1e-6).all() and entry.beta_var.sum() <= 1.0 + 1e-6
        betas = np.stack([np.asarray(entry.model.sample_beta(s), np.float64)[0] for s in range(1500)])
        assert np.var(betas @ b[0]) == pytest.approx(float(entry.beta_sigma[0]) ** 2, rel=0.15)
        assert entry.beta_names()[0].startswith("Curl 1 (")


def test_latents_follow_the_sliders():
    from perm_hair.core import model, params
    entry = model.get_model("")
    p = params.HairParams(seed_theta=3, seed_beta=4, theta_sliders=[0.0, 2.0], beta_sliders=[-1.0])
    t = params.theta_latent(entry, p)
    base = entry.model.sample_theta(3, truncation=p.truncation)
    np.testing.assert_allclose(t - base, np.tile(2.0 * entry.theta_sigma[1] * entry.theta_dirs[1], (len(t), 1)),
                               atol=1e-5)
    b = params.beta_latent(entry, p)
    base = entry.model.sample_beta(4, entry.model.sample_theta(3, truncation=1.0))  # the β rule's draw
    np.testing.assert_allclose(b - base, np.tile(-entry.beta_sigma[0] * entry.beta_dirs[0], (len(b), 1)), atol=1e-4)


def test_beta_is_drawn_for_the_seeds_haircut_under_the_models_rule():
    """With the shipped model's β rejection rule, β = sample_beta(seed_β, θ of seed_θ at ψ 1): a draw that
    spoils that haircut is redrawn (fewer spoilt strands), a passing one is the seed's own draw; ψ and the θ
    sliders never move β; beta_rule off gives the seed's draw alone."""
    from perm_hair.core import model, params
    entry = model.get_model("")
    m = entry.model
    rule = entry.beta_rule
    assert rule is not None and rule["max_tries"] > 1, "the shipped model has a β rejection rule"
    theta1 = np.asarray(m.sample_theta(3, truncation=1.0), np.float32)
    redrawn = passed = None
    for seed in range(60):
        p = params.HairParams(seed_theta=3, seed_beta=seed)
        b = params.beta_latent(entry, p)
        own = np.asarray(m.sample_beta(seed), np.float32)
        if not np.array_equal(b, own) and redrawn is None:
            redrawn = (seed, b, own)
        elif np.array_equal(b, own) and passed is None:
            passed = seed
        if redrawn is not None and passed is not None:
            break
    assert redrawn is not None and passed is not None, "60 seeds: expected both a passing and a redrawn β"
    seed, b, own = redrawn
    np.testing.assert_array_equal(b, m.sample_beta(seed, theta1))
    assert entry.beta_base(seed, 3)[1] == m.last_beta_draws() > 1
    limits = {k: rule[k] for k in ("margin", "min_length", "max_curvature", "kink_min_reach")}
    assert m.hair_artefact_share(theta1, own, **limits) > rule["max_share"]
    assert m.hair_artefact_share(theta1, b, **limits) < m.hair_artefact_share(theta1, own, **limits)
    # ψ and the θ sliders never redraw β; Seed θ may; the rule off: the seed's draw alone.
    p = params.HairParams(seed_theta=3, seed_beta=seed, truncation=0.4, theta_sliders=[2.0, -1.0])
    np.testing.assert_array_equal(params.beta_latent(entry, p), b)
    p.beta_rule = False
    np.testing.assert_array_equal(params.beta_latent(entry, p), own)
    p = params.HairParams(seed_theta=11, seed_beta=seed)
    np.testing.assert_array_equal(params.beta_latent(entry, p),
                                  m.sample_beta(seed, m.sample_theta(11, truncation=1.0)))


def test_interpolation_and_transfer_math():
    from perm_hair.core import edits
    rng = np.random.default_rng(0)
    a = (rng.normal(size=(8, 4)).astype(np.float32), rng.normal(size=(3, 4)).astype(np.float32))
    b = (rng.normal(size=(8, 4)).astype(np.float32), rng.normal(size=(3, 4)).astype(np.float32))
    th, be = edits.interpolate(a, b, 0.25, "both")
    np.testing.assert_allclose(th, 0.75 * a[0] + 0.25 * b[0], atol=1e-6)
    np.testing.assert_allclose(be, 0.75 * a[1] + 0.25 * b[1], atol=1e-6)
    th, be = edits.interpolate(a, b, 0.25, "theta")
    np.testing.assert_array_equal(be, a[1])
    with pytest.raises(ValueError, match="t must be"):
        edits.interpolate(a, b, float("nan"))
    th, be = edits.transfer_curls(a[0], a[1], b[1])
    np.testing.assert_array_equal(th, a[0])
    np.testing.assert_array_equal(be, b[1])
    with pytest.raises(ValueError, match="different models"):
        edits.transfer_curls(a[0], a[1], b[1][:2])


def test_theta_sliders_of_a_theta_prior_follow_its_axes_in_w_plus():
    """A θ prior in W+ (perm model fit-theta-prior): the Haircut sliders are its principal axes, one offset per
    layer, so sampled θ vary along slider 1 by its σ and a slider moves θ along its axis."""
    import perm
    from perm_hair.core import model, params
    m = perm.Model.random("tiny", seed=3)
    nws, wd = m.theta_ws, m.w_dim
    rng = np.random.default_rng(7)
    # Orthogonal axes of decreasing length in the flattened W+ space.
    q, _ = np.linalg.qr(rng.standard_normal((nws * wd, 3)))
    axes = (q.T * np.array([3.0, 2.0, 1.0])[:, None]).reshape(3, nws, wd).astype(np.float32)
    mean = (0.1 * rng.standard_normal((nws, wd))).astype(np.float32)
    m.set_theta_prior(mean, axes)
    d, sigma, var = model.theta_directions(m)
    assert d.shape == (3, nws * wd)
    np.testing.assert_allclose(d @ d.T, np.eye(3), atol=1e-5)
    np.testing.assert_allclose(sigma, [3.0, 2.0, 1.0], rtol=1e-5)
    np.testing.assert_allclose(var, np.array([9.0, 4.0, 1.0]) / 14.0, rtol=1e-5)
    thetas = np.stack([np.asarray(m.sample_theta(s), np.float64).ravel() for s in range(1500)])
    assert np.var(thetas @ d[0]) == pytest.approx(9.0, rel=0.15)
    entry = model.ModelEntry(m, "theta-prior-test")
    p = params.HairParams(seed_theta=3, theta_sliders=[0.0, 1.5])
    t = params.theta_latent(entry, p)
    np.testing.assert_allclose(t - m.sample_theta(3, truncation=p.truncation), (1.5 * 2.0 * d[1]).reshape(nws, wd),
                               atol=1e-4)
    # A prior in Z: the sliders are W's principal directions of mapping(z) with z from the prior.
    zmean = np.zeros(m.z_dim, np.float32)
    zaxes = np.zeros((2, m.z_dim), np.float32)
    zaxes[0, 0], zaxes[1, 1] = 4.0, 0.5
    m.set_theta_prior(zmean, zaxes, space="z")
    dz, sz, _ = model.theta_directions(m, count=4)
    assert dz.shape == (4, wd)
    ws = np.asarray(m.map(np.asarray([zmean + u @ zaxes for u in rng.standard_normal((800, 2))], np.float32)),
                    np.float64)
    assert np.var((ws - ws.mean(0)) @ dz[0]) == pytest.approx(float(sz[0]) ** 2, rel=0.2)
    m.set_theta_prior(None)
    assert model.theta_directions(m, count=4)[0].shape == (4, wd)  # back to W = mapping(z)


def test_beta_directions_of_a_mixture_prior_are_its_overall_principal_axes():
    """A mixture β prior (perm model fit-beta-prior --components K): the Curl sliders follow the principal axes
    of its overall covariance (within the components plus between their means), so sampled β vary along
    Curl 1 by its σ."""
    import perm
    from perm_hair.core import model
    m = perm.Model.random("tiny", seed=3)
    wd = m.w_dim
    rng = np.random.default_rng(5)
    # Two components: their means 8 apart along e_0 (the largest spread), small random axes.
    means = np.zeros((2, wd), np.float32)
    means[1, 0] = 8.0
    axes = (0.3 * rng.standard_normal((2, 4, wd))).astype(np.float32)
    m.set_beta_prior(means, axes, np.array([1.0, 1.0], np.float32))
    d, sigma, var = model.beta_directions(m, count=4)
    np.testing.assert_allclose(d @ d.T, np.eye(4), atol=1e-5)
    assert abs(d[0, 0]) > 0.99, d[0, :4]  # the axis between the two means
    betas = np.stack([np.asarray(m.sample_beta(s), np.float64)[0] for s in range(1500)])
    assert np.var(betas @ d[0]) == pytest.approx(float(sigma[0]) ** 2, rel=0.15)
    assert np.var(betas @ d[1]) == pytest.approx(float(sigma[1]) ** 2, rel=0.15)
    assert (np.diff(sigma) <= 1e-6).all() and var.sum() <= 1.0 + 1e-6
    m.set_beta_prior(None)
    assert m.beta_prior() is None
    with pytest.raises(ValueError, match="needs weights"):
        m.set_beta_prior(means, axes)


def test_seed_curls_follow_the_beta_rule_switch_at_seed_theta_zero():
    """The seed's curls key the β rule apart from seed θ (seed θ 0 with the rule on is not 'off')."""
    from perm_hair.core import model, params
    entry = model.get_model("")
    m = entry.model
    theta0 = np.asarray(m.sample_theta(0, truncation=1.0), np.float32)
    seed = next(s for s in range(80) if not np.array_equal(m.sample_beta(s, theta0), m.sample_beta(s)))
    on = params.beta_base(entry, params.HairParams(seed_theta=0, seed_beta=seed))
    np.testing.assert_array_equal(on, m.sample_beta(seed, theta0))
    off = params.beta_base(entry, params.HairParams(seed_theta=0, seed_beta=seed, beta_rule=False))
    np.testing.assert_array_equal(off, m.sample_beta(seed))
    np.testing.assert_array_equal(params.beta_base(entry, params.HairParams(seed_theta=0, seed_beta=seed)), on)


def test_the_core_never_imports_bpy():
    """core/ is the add-on's bpy-free layer: importing all of it in a fresh interpreter pulls in no bpy."""
    import os
    import subprocess
    import sys
    here = os.path.dirname(os.path.abspath(__file__))
    code = ("import sys, pkgutil, importlib\n"
            "import perm_hair.core as c\n"
            "for m in pkgutil.iter_modules(c.__path__):\n"
            "    importlib.import_module('perm_hair.core.' + m.name)\n"
            "print(sorted(k for k in sys.modules if k == 'bpy' or k.startswith('bpy.')))\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=here)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


def test_semantic_descriptors_read_length_curl_and_curl_size_off_closed_form_strands():
    from perm_hair.core import heads, semantic
    box = semantic.FaceBox(heads.template())
    n, P = 200, 64
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    roots = box.centre + np.stack([0.06 * np.cos(a), 0.06 * np.sin(a), np.full(n, 0.11)], 1)
    s = np.linspace(0, 1, P)

    def helix(radius, period, length=0.3):
        pts = np.repeat(roots[:, None], P, 1).copy()
        turns = length / np.hypot(2 * np.pi * radius, period)
        t = 2 * np.pi * turns * s
        pts[..., 0] += radius * (np.cos(t) - 1)
        pts[..., 1] += radius * np.sin(t)
        pts[..., 2] -= period * turns * s
        return pts

    straight = np.repeat(roots[:, None], P, 1).copy()
    straight[..., 2] -= 0.3 * s
    d = semantic.descriptors(straight, box)
    assert d["length"] == pytest.approx(0.3, rel=1e-6) and d["curl"] == pytest.approx(0.0, abs=1e-9)
    assert d["curl_size"] == pytest.approx(1.0) and d["parting"] == pytest.approx(0.0, abs=1e-9)
    coil = semantic.descriptors(helix(0.01, 0.04), box)
    # A helix of radius r, pitch p has curvature r / (r^2 + (p / 2 pi)^2).
    assert coil["curl_size"] == pytest.approx((0.01 ** 2 + (0.04 / (2 * np.pi)) ** 2) / 0.01, rel=0.03)
    assert coil["length"] == pytest.approx(0.3, rel=0.01) and 0.3 < coil["curl"] < 1.0
    wide = semantic.descriptors(helix(0.02, 0.04), box)
    assert wide["curl_size"] > coil["curl_size"] and wide["volume"] > coil["volume"]
    swept = straight.copy()
    swept[:, 1:, 0] += 0.05 * np.linspace(0, 1, P - 1)
    assert semantic.descriptors(swept, box)["parting"] > 0.1


# The add-on's layers, lowest first: a module imports only modules of its own or a lower layer (the
# upper layers reach down through listeners: hair.on_params_stored, live.set_params_source).
LAYERS = [{"core", "batch"}, {"curves", "scene", "modal"}, {"hair"}, {"live"}, {"props"}, {"api"},
          {"ops", "fit_ops"}, {"ui"}, {"__init__"}]


def _package_imports(path):
    import ast
    deps = set()
    for node in ast.walk(ast.parse(open(path, encoding="utf-8").read())):
        if isinstance(node, ast.ImportFrom) and node.level == 1:
            deps.update([node.module.split(".")[0]] if node.module else [a.name for a in node.names])
    return deps


def test_the_add_on_layers_import_one_way():
    import glob
    import os
    rank = {m: i for i, layer in enumerate(LAYERS) for m in layer}
    pkg = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "perm_hair")
    files = sorted(glob.glob(os.path.join(pkg, "*.py")))
    assert len(files) >= 10, files
    upward = []
    for f in files:
        mod = os.path.basename(f)[:-3]
        assert mod in rank, "perm_hair/%s.py has no layer in LAYERS" % mod
        upward += ["%s -> %s" % (mod, d) for d in _package_imports(f) if rank.get(d, -1) > rank[mod]]
    assert upward == [], upward


def test_parameter_parsing_fuzzed_raises_only_value_errors():
    """HairParams.from_dict on random field values (what a crafted .blend or JSON holds): it accepts them or
    raises ValueError naming the field, never TypeError / OverflowError (the panel catches ValueError)."""
    import random
    from perm_hair.core.params import HairParams
    rng = random.Random(7)
    fields = list(HairParams.__dataclass_fields__)
    weird = [None, "x", "", [], [1, 2], {"a": 1}, b"\x00", True, 10 ** 400, -10 ** 400, float("nan"),
             float("inf"), -1, 0, 1e308, -1e-308, 2 ** 63, [float("nan")] * 3, ["a"], [[1]], [10 ** 400]]
    for _ in range(3000):
        d = HairParams().to_dict()
        for k in rng.sample(fields, rng.randint(1, 3)):
            d[k] = rng.choice(weird)
        try:
            HairParams.from_dict(d)
        except ValueError:
            pass
    for bad in ([], "roots", 3, None):
        with pytest.raises(ValueError, match="JSON object"):
            HairParams.from_dict(bad)
    with pytest.raises(ValueError, match="parameter roots: expected 1000..100000, got a 401-digit number"):
        HairParams.from_dict({"roots": 10 ** 400})


def _fuzzing():
    """native/tests/python/fuzzing.py: the seeded mutator and the bounded, memory-limited harness."""
    import os
    import sys
    here = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "native", "tests", "python")
    if here not in sys.path:
        sys.path.insert(0, here)
    import fuzzing
    return fuzzing


def test_stored_parameter_text_fuzzed_raises_only_value_errors(tmp_path):
    """HairParams.from_json (what a hair object's perm_params holds) on mutated JSON text: byte flips, huge
    integers, deep nests, structural edits. It accepts the text or raises ValueError with a message, never
    RecursionError / OverflowError / TypeError, within the case time and memory limits."""
    import json
    from perm_hair.core.params import HairParams
    fz = _fuzzing()
    seeds = [json.dumps(HairParams().to_dict(), sort_keys=True).encode(),
             json.dumps(HairParams(seed_theta=5, truncation=1.2, roots=2000, show_guides=True,
                                   theta_sliders=[0.5, -1.0]).to_dict()).encode()]
    assert HairParams.from_json(seeds[1]).truncation == 1.2  # the seeds are valid
    result = fz.run(HairParams.from_json, lambda rng: fz.json_mutant(rng, seeds), (ValueError,), str(tmp_path),
                    prefix="parameter", seed=21)
    assert result["cases"] >= 200 and not result["failures"], fz.report(result)
    with pytest.raises(ValueError, match="parameters: not a JSON object of fields"):
        HairParams.from_json("[" * 100000)


class _FakeEntry:
    """What semantic.cached reads of a model entry: its key (a name: no file) and its direction counts."""
    key = "fuzz-model"
    theta_dirs = np.zeros((3, 4))
    beta_dirs = np.zeros((2, 4))


def test_semantic_slider_cache_fuzzed(tmp_path, monkeypatch):
    """The semantic sliders' cache file (the user's cache folder) mutated: _parse raises only ValueError, and
    cached() never raises (a bad cache is ignored, and measured again)."""
    import json
    from perm_hair.core import semantic
    fz = _fuzzing()
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    entry = _FakeEntry()
    sliders = [semantic.SemanticSlider("Length", "theta", "length", "cm", [1.0, 0.0, 0.0], 3.1,
                                       {k: 0.1 for k in semantic.DESCRIPTORS}),
               semantic.SemanticSlider("Curl amount", "beta", "curl", "", [0.6, 0.8], 0.2, {"curl": 1.0})]
    seed = json.dumps(semantic.to_json(entry, sliders, samples=8)).encode()
    assert [s.name for s in semantic._parse(json.loads(seed), entry)] == ["Length", "Curl amount"]
    path = tmp_path / "cache" / "perm_hair" / "semantic" / (semantic.model_key(entry) + ".json")
    path.parent.mkdir(parents=True)

    def parse(data):
        semantic._parse(json.loads(data), entry)

    def not_json_is_skipped(rng):  # _parse only sees what json.loads accepts
        while True:
            data = fz.json_mutant(rng, [seed])
            try:
                json.loads(data)
                return data
            except (ValueError, RecursionError):
                pass

    result = fz.run(parse, not_json_is_skipped, (ValueError,), str(tmp_path / "parse"), prefix="semantic slider",
                    seed=22)
    assert result["cases"] >= 200 and not result["failures"], fz.report(result)

    def cached(data):
        path.write_bytes(data)
        semantic._cache.clear()
        got = semantic.cached(entry)
        assert got is None or all(isinstance(s, semantic.SemanticSlider) for s in got)

    result = fz.run(cached, lambda rng: fz.json_mutant(rng, [seed]), (), str(tmp_path / "cached"), seed=23)
    assert result["cases"] >= 200 and not result["failures"], fz.report(result)
    # what the fuzzing found: a 400-digit per_step (OverflowError), a missing field (KeyError), a string as u
    rec = json.loads(seed)["sliders"][0]
    for edit, msg in (({"per_step": 10 ** 400}, "per_step: expected a number"), ({"u": "abc"}, "u: expected a list"),
                      ({"name": None}, "name: expected a string")):
        with pytest.raises(ValueError, match=msg):
            semantic.SemanticSlider.from_dict(dict(rec, **edit))
    with pytest.raises(ValueError, match="missing 'leakage'"):
        semantic.SemanticSlider.from_dict({k: v for k, v in rec.items() if k != "leakage"})


def test_preset_listing_fuzzed_skips_bad_files(tmp_path, monkeypatch):
    """A mutated preset file in the user's preset folder: list_presets skips it or lists it by a string
    name, and never raises (the panel lists presets on every redraw)."""
    import json
    from perm_hair.core import presets
    fz = _fuzzing()
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))
    folder = tmp_path / "config" / "perm_hair" / "presets"
    folder.mkdir(parents=True)
    good = {"format": "perm-params", "version": 1, "frame": "blender", "theta": [0.0] * 4, "theta_shape": [2, 2],
            "beta": [0.0] * 4, "beta_shape": [2, 2], "preset": {"name": "Bob", "settings": {"roots": 2000}}}
    (folder / "a.json").write_text(json.dumps(dict(good, preset={"name": "Alpha"})))
    seeds = [json.dumps(good).encode()]

    def target(data):
        (folder / "b.json").write_bytes(data)
        listed = presets.list_presets()
        assert all(isinstance(n, str) for n, _, _ in listed) and "Alpha" in [n for n, _, _ in listed]

    # (each case lists the shipped presets too, ~30 ms: fewer cases than the other targets)
    result = fz.run(target, lambda rng: fz.json_mutant(rng, seeds), (), str(tmp_path / "cases"), seed=24,
                    cases_min=60)
    assert result["cases"] >= 60 and not result["failures"], fz.report(result)
    # what the fuzzing found: a name that is a list (unhashable) or a number (unsortable among strings)
    for name in ([1], 7, {"a": 1}):
        (folder / "b.json").write_text(json.dumps(dict(good, preset={"name": name})))
        assert [n for n, _, _ in presets.list_presets() if not isinstance(n, str)] == []


def test_engine_results_are_their_own_arrays_and_guides_come_from_the_same_call():
    # The engine's positions come straight from the model's pooled arrays (no copy): a later update must never
    # write into an earlier result, and the guides are those of the same evaluation (no second decode).
    from perm_hair.core import engine, model, params
    entry = model.get_model("")
    p = params.HairParams(seed_theta=3, seed_beta=4, roots=2000, points=16, show_guides=True).validate()
    eng = engine.HairEngine()
    th = params.theta_latent(entry, p)
    b1, b2 = params.beta_latent(entry, p), entry.model.sample_beta(9)
    r1 = eng.generate(p, th, b1, guides=True)
    c1 = r1.positions.copy()
    r2 = eng.generate(p, th, b2, guides=True)
    np.testing.assert_array_equal(r1.positions, c1)
    assert not np.shares_memory(r1.positions, r2.positions)
    assert not np.array_equal(r1.positions, r2.positions)
    ref = entry.model.generate(th, b2, eng.head.to_template(eng.roots))
    want = engine.resample_uniform(ref.guide_strands, p.points).reshape(-1, 3)
    np.testing.assert_allclose(r2.guides, eng.head.to_head_frame(np.ascontiguousarray(want)), atol=1e-6)
    assert r2.timings["total"] >= r2.timings["decode"]


def test_fast_residual_only_for_paper_models_on_cpus_with_bf16():
    from perm_hair.core.model import use_fast_residual

    class Stub:
        def __init__(self, name):
            self.name, self.residual_bf16 = name, False

    paper, compact = Stub("paper"), Stub("compact")
    assert use_fast_residual(paper, {"bf16": True}) and paper.residual_bf16 is True
    assert not use_fast_residual(compact, {"bf16": True}) and compact.residual_bf16 is False
    other = Stub("paper")
    assert not use_fast_residual(other, {"bf16": False}) and other.residual_bf16 is False
    assert not use_fast_residual(Stub("paper"), {})  # a module without the field

    class Old:  # a native module from before the setting
        name = "paper"
    assert not use_fast_residual(Old(), {"bf16": True})
