"""perm.Model from Python: load/save, sampling (numpy's legacy stream for the official mode), generate,
caching, gradients against finite differences, GIL release, clear errors."""
import os
import threading
import time

import numpy as np
import pytest

import perm


@pytest.fixture(scope="module")
def codec():
    # A small codec from two groom styles is plenty for a random-weight model.
    head = perm.default_head()
    env = perm.groom.GroomEnvironment(head)
    pos, normals, _ = head.sample_roots(300, seed=2)
    strands = [env.grow(perm.groom.sample_style(s), pos, normals, 100)[0] for s in (0, 1, 2)]
    return perm.StrandCodec.fit(strands, 64, True)


@pytest.fixture(scope="module")
def model(codec):
    return perm.Model.random("tiny", seed=3, codec=codec)


@pytest.fixture(scope="module")
def roots():
    pos, _, _ = perm.default_head().sample_roots(200, seed=5)
    return pos


def test_shapes_and_config(model):
    assert model.name == "tiny"
    assert model.config["superres"]["resolution"] == model.texture_resolution == 32
    theta, beta = model.sample(1, truncation=0.7)
    assert theta.shape == (model.theta_ws, model.w_dim) and theta.dtype == np.float32
    assert beta.shape == (model.beta_ws, model.w_dim)
    assert model.theta_avg().shape == theta.shape and model.beta_avg().shape == beta.shape


def test_shared_draw_reproduces_numpy_legacy_randn(model):
    # The official code: theta = z = RandomState(seed).randn(z_dim), beta = the same vector as w.
    z = np.random.RandomState(123).randn(model.z_dim)
    np.testing.assert_array_equal(perm.train.legacy_randn(123, model.z_dim), z)
    theta, beta = model.sample(123, shared_draw=True)
    np.testing.assert_array_equal(beta, np.tile(z.astype(np.float32), (model.beta_ws, 1)))
    np.testing.assert_allclose(theta[0], model.map(z[None].astype(np.float32))[0], rtol=0, atol=0)


def test_generate_and_cache(model, roots):
    theta, beta = model.sample(4)
    out = model.generate(theta, beta, roots, filter=False)
    assert out.strands.num_strands == 200 and out.strands.uniform_size == 100
    pts = out.strands.points.reshape(200, 100, 3)
    np.testing.assert_array_equal(pts[:, 0], roots)  # strands start at their roots
    assert out.texture.shape == (64, 32, 32) and out.mask.shape == (1, 8, 8)
    assert out.guide_strands.num_strands == 64
    assert {"guide", "superres", "residual", "decode"} <= set(out.timings)
    # beta only: G and F are reused, and the result equals a fresh model's.
    beta2 = model.sample_beta(9)
    out2 = model.generate(theta, beta2, roots, filter=False)
    assert "guide" not in out2.timings and "residual" in out2.timings
    fresh = perm.Model.random("tiny", seed=3, codec=model.codec)
    np.testing.assert_array_equal(fresh.generate(theta, beta2, roots, filter=False).strands.points, out2.strands.points)
    # The earlier result object is a copy: unchanged by later calls.
    np.testing.assert_array_equal(out.strands.points.reshape(200, 100, 3)[:, 0], roots)
    assert not np.array_equal(out.strands.points, out2.strands.points)


def test_generate_hands_over_its_strands_without_a_copy_and_they_stay_valid(codec, roots):
    # The output owns its strands (moved out of the model); their buffer is reused only once nothing holds
    # it. Every result must equal a fresh model's, stay unchanged by later calls and outlive the model.
    m = perm.Model.random("tiny", seed=3, codec=codec)
    fresh = perm.Model.random("tiny", seed=3, codec=codec)
    theta = m.sample(4)[0]
    betas = [m.sample_beta(s) for s in (9, 10, 11, 12)]
    held, copies = [], []
    for b in betas:  # keeps every result: no buffer can come back to the pool
        out = m.generate(theta, b, roots, filter=False)
        held.append(out)
        copies.append(np.array(out.strands.points))
    for b, c in zip(betas, copies):
        np.testing.assert_array_equal(fresh.generate(theta, b, roots, filter=False).strands.points, c)
    for out, c in zip(held, copies):
        np.testing.assert_array_equal(out.strands.points, c)
    # Dropped results lend their buffers to later calls, which give the same floats.
    view = held[0].strands.points  # a view keeps its result (and buffer) alive
    del held[1:], out
    for b, c in zip(betas * 2, copies * 2):
        np.testing.assert_array_equal(m.generate(theta, b, roots, filter=False).strands.points, c)
    np.testing.assert_array_equal(view, copies[0])
    # After the model is gone, its outputs and their views are intact.
    last = m.generate(theta, betas[2], roots, filter=False)
    pts = last.strands.points
    del m
    import gc
    gc.collect()
    np.testing.assert_array_equal(view, copies[0])
    np.testing.assert_array_equal(pts, copies[2])
    np.testing.assert_array_equal(last.strands.points, copies[2])
    assert len(last.kept) == len(roots)


def test_generate_points_arrays_belong_to_the_caller_and_buffers_are_reused(model, roots):
    theta, beta = model.sample(6)
    beta2 = model.sample_beta(7)
    a1, _ = model.generate_points(theta, beta, roots, 100, filter=False)
    c1 = a1.copy()
    ref = model.generate(theta, beta, roots, filter=False).strands.points.reshape(len(roots), 100, 3)
    np.testing.assert_array_equal(a1, ref)  # the same strands as generate (100 points: as decoded)
    a2, _ = model.generate_points(theta, beta2, roots, 100, filter=False)
    a3, _ = model.generate_points(theta, beta, roots, 100, filter=False)
    np.testing.assert_array_equal(a1, c1)  # later calls never wrote into a live array
    np.testing.assert_array_equal(a3, c1)
    assert not np.array_equal(a2, c1)
    assert not (np.shares_memory(a1, a2) or np.shares_memory(a1, a3) or np.shares_memory(a2, a3))
    # A dropped array's buffer is the next call's: the same address, no fresh pages.
    addr = a2.__array_interface__["data"][0]
    c2 = a2.copy()
    del a2
    a4, _ = model.generate_points(theta, beta2, roots, 100, filter=False)
    assert a4.__array_interface__["data"][0] == addr
    np.testing.assert_array_equal(a4, c2)
    model.release_buffers()
    # guide_strands(): those of the last call's theta, as generate returns them.
    np.testing.assert_array_equal(model.guide_strands().points,
                                  model.generate(theta, beta, roots).guide_strands.points)


def test_generate_points_out_is_validated_naming_the_problem(model, roots):
    theta, beta = model.sample(6)
    n, P = len(roots), 8
    good, _ = model.generate_points(theta, beta, roots, P, filter=False)
    for out in (np.empty((n, P, 3), np.float32), np.empty((n * P, 3), np.float32)):
        same, _ = model.generate_points(theta, beta, roots, P, out=out, filter=False)
        assert same is out
        np.testing.assert_array_equal(out.reshape(n, P, 3), good)
    bad = [
        (np.empty((n, P, 3), np.float64), "dtype float32"),
        (np.empty((n, P, 3), np.int32), "dtype float32"),
        (np.empty((n, P + 1, 3), np.float32), r"shape \(%d, %d, 3\)" % (n, P)),
        (np.empty((n * P * 3,), np.float32), "shape"),
        (np.empty((n, P, 6), np.float32)[:, :, ::2], "C-contiguous"),
        (np.empty((P, n, 3), np.float32).transpose(1, 0, 2), "C-contiguous"),
        ([[0.0, 0.0, 0.0]] * (n * P), "numpy array"),
    ]
    ro = np.empty((n, P, 3), np.float32)
    ro.flags.writeable = False
    bad.append((ro, "read-only"))
    for out, match in bad:
        with pytest.raises(ValueError, match=match):
            model.generate_points(theta, beta, roots, P, out=out, filter=False)


def test_timings_cover_the_whole_call(model, roots):
    theta, beta = model.sample(8)
    beta2 = model.sample_beta(3)
    def busy(t, concurrent):
        # The stages' time inside the call; G -> F and D side by side (2-3 threads) overlap in time.
        nets = t.get("guide", 0) + t.get("superres", 0)
        nets = max(nets, t.get("residual", 0)) if concurrent else nets + t.get("residual", 0)
        return nets + sum(v for k, v in t.items() if k not in ("guide", "superres", "residual", "total"))

    for b in (beta, beta2, beta2):  # every stage, then D only, then the decode only
        out = model.generate(theta, b, roots)
        t = out.timings
        assert {"decode", "output", "total"} <= set(t)
        assert t["total"] >= busy(t, out.branches_concurrent) > 0
        assert model.last_timings() == dict(t)
        model.generate_points(theta, b, roots, 16)
        t = model.last_timings()
        assert {"decode", "points", "output", "total"} <= set(t)
        assert t["total"] >= busy(t, "guide" in t and "residual" in t and perm.system_info()["max_threads"] in (2, 3))


def test_filter_report(model, roots):
    theta, beta = model.sample(5)
    out = model.generate(theta, beta, roots, mask_threshold=2.0)
    assert out.report == {"roots": 200, "kept": 0, "bald": 200, "short": 0}
    out = model.generate(theta, beta, roots, mask_threshold=-1.0, min_length=0.0)
    assert out.report["kept"] == 200 and list(out.kept) == list(range(200))


def test_gradients_match_finite_differences(model, roots):
    theta, beta = model.sample(6)
    rng = np.random.default_rng(0)
    a = rng.standard_normal((200, 100, 3)).astype(np.float32)

    def loss(t, b):
        return float(np.sum(a.astype(np.float64) * model.generate(t, b, roots, filter=False).strands.points.reshape(200, 100, 3)))

    loss(theta, beta)
    gt, gb = model.backward(a)
    assert gt.shape == theta.shape and gb.shape == beta.shape
    eps = 1e-3
    for which, x, g in (("theta", theta, gt), ("beta", beta, gb)):
        for _ in range(3):
            i = tuple(rng.integers(0, s) for s in x.shape)
            xp, xm = x.copy(), x.copy()
            xp[i] += eps
            xm[i] -= eps
            fd = (loss(xp, beta) - loss(xm, beta)) / (2 * eps) if which == "theta" else \
                 (loss(theta, xp) - loss(theta, xm)) / (2 * eps)
            assert g[i] == pytest.approx(fd, rel=0.05, abs=0.05), (which, i)
    with pytest.raises(ValueError, match="grad_points"):
        model.generate(theta, beta, roots, filter=False)
        model.backward(a[:10])


def test_grad_enabled_keeps_the_bits_and_the_gradients(model, roots):
    theta, beta = model.sample(8)
    a = np.random.default_rng(1).standard_normal((200, 100, 3)).astype(np.float32)
    assert model.grad_enabled is False  # inference by default
    off = model.generate(theta, beta, roots, filter=False).strands.points.copy()
    g_off = model.backward(a)  # reruns the stages the generate ran for inference
    model.grad_enabled = True
    try:
        t2, b2 = model.sample(9)
        model.generate(t2, b2, roots, filter=False)  # other latents in between: both stages rerun in grad mode
        on = model.generate(theta, beta, roots, filter=False).strands.points.copy()
        g_on = model.backward(a)
    finally:
        model.grad_enabled = False
    assert np.array_equal(on, off)
    for x, y in zip(g_on, g_off):
        assert np.array_equal(x, y)


def test_residual_bf16_moves_the_shipped_models_points_by_far_less_than_a_millimetre():
    # D in bfloat16 (PermModel.residual_bf16): on the shipped model at 10k roots, 3 samples. With AVX512-BF16 the
    # points move (it ran) but by less than 0.5 mm anywhere; without it nothing changes.
    m = perm.Model.load(perm.default_model_path())
    pos, _, _ = perm.default_head().sample_roots(10000, seed=5)
    assert m.residual_bf16 is False
    worst = 0.0
    for seed in range(3):
        theta, beta = m.sample(seed)
        m.residual_bf16 = False
        a = m.generate(theta, beta, pos, filter=False).strands.points.copy()
        m.residual_bf16 = True
        b = m.generate(theta, beta, pos, filter=False).strands.points.copy()
        worst = max(worst, float(np.linalg.norm((a - b).reshape(-1, 3), axis=1).max()))
    if perm.system_info()["bf16"]:
        assert 0.0 < worst < 5e-4, worst
    else:
        assert worst == 0.0


def test_save_load_roundtrip_and_bad_files(model, roots, tmp_path):
    path = tmp_path / "m.safetensors"
    model.save(path, {"licence": "test"})
    back = perm.Model.load(str(path))
    assert back.metadata["licence"] == "test" and back.config == model.config
    theta, beta = model.sample(7)
    np.testing.assert_array_equal(back.generate(theta, beta, roots).strands.points,
                                  model.generate(theta, beta, roots).strands.points)
    data = path.read_bytes()
    bad = tmp_path / "cut.safetensors"
    bad.write_bytes(data[: len(data) // 3])
    with pytest.raises(ValueError):
        perm.Model.load(str(bad))
    with pytest.raises(FileNotFoundError):
        perm.Model.load(str(tmp_path / "missing.safetensors"))


def test_bad_latents_are_named(model, roots):
    theta, beta = model.sample(8)
    with pytest.raises(ValueError, match="theta"):
        model.generate(theta[:2], beta, roots)
    bad = beta.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="beta"):
        model.generate(theta, bad, roots)
    with pytest.raises(ValueError, match="roots"):
        model.generate(theta, beta, roots[:, :2])


def test_generate_releases_the_gil(codec, roots):
    # While one thread runs a long generate, another Python thread keeps running.
    m = perm.Model.random("compact", seed=1, codec=codec)
    theta, beta = m.sample(1)
    ticks = []
    stop = threading.Event()

    def ticker():
        while not stop.is_set():
            ticks.append(time.perf_counter())
            time.sleep(0.001)

    t = threading.Thread(target=ticker)
    t.start()
    t0 = time.perf_counter()
    m.generate(theta, beta, roots)
    t1 = time.perf_counter()
    stop.set()
    t.join()
    during = [x for x in ticks if t0 < x < t1]
    assert len(during) >= 3, f"only {len(during)} ticks during a {1000 * (t1 - t0):.0f} ms generate"


def test_cli_random_info_generate(tmp_path, perm_cli, assets_dir):
    import json
    import subprocess
    codec_path = os.path.join(assets_dir, "models", "codec.safetensors")
    model_path = tmp_path / "tiny.safetensors"
    run = lambda *a: subprocess.run([perm_cli, *map(str, a)], capture_output=True, text=True)
    r = run("model", "random", "--config", "tiny", "--codec", codec_path, "--seed", 2, "--out", model_path)
    assert r.returncode == 0, r.stderr
    r = run("model", "info", model_path)
    assert r.returncode == 0 and "configuration 'tiny'" in r.stdout
    assert "beta prior: none" in r.stdout  # a random model has none
    out, params = tmp_path / "h.data", tmp_path / "p.json"
    r = run("generate", model_path, "--head", os.path.join(assets_dir, "head"), "--roots", 500, "--seed", 4,
            "--truncation", 0.7, "--out", out, "--params", params, "--no-filter")
    assert r.returncode == 0, r.stderr
    hair = perm.io.read_hair(str(out))
    assert hair.num_strands == 500 and hair.uniform_size == 100
    p = json.loads(params.read_text())
    # The CLI's parameters reproduce its hair through the Python API.
    m = perm.Model.load(str(model_path))
    theta = np.asarray(p["theta"], np.float32).reshape(p["theta_shape"])
    beta = np.asarray(p["beta"], np.float32).reshape(p["beta_shape"])
    np.testing.assert_array_equal(theta, m.sample_theta(4, 0.7))
    pos, _, _ = perm.default_head().sample_roots(500, seed=0)
    np.testing.assert_allclose(m.generate(theta, beta, pos, filter=False).strands.points, hair.points, atol=1e-6)
    # Errors are one clear line, exit status 1.
    r = run("generate", tmp_path / "missing.safetensors", "--head", os.path.join(assets_dir, "head"), "--out", out)
    assert r.returncode == 1 and "perm: error:" in r.stderr


def test_fit3d_from_python_with_progress_and_cancel(model):
    pos, _, _ = perm.default_head().sample_roots(200, seed=8)
    theta, beta = model.sample(30, truncation=0.8)
    target = model.generate(theta, beta, pos, filter=False).strands
    seen = []
    r = model.fit3d(target, warmup_steps=5, steps=15, roots_per_step=100,
                    progress=lambda step, total, loss: seen.append((step, total)) or True)
    assert seen[-1] == (20, 20) and not r.cancelled
    assert r.position_error < r.initial_position_error
    out = model.generate(r.theta, r.beta, pos, filter=False).strands
    assert np.mean(np.linalg.norm(out.points - target.points, axis=1)) == pytest.approx(r.position_error, rel=1e-5)
    r2 = model.fit3d(target, progress=lambda step, total, loss: step < 3)
    assert r2.cancelled
    with pytest.raises(ValueError, match="100 points"):
        model.fit3d(perm.Strands.from_array(np.zeros((3, 50, 3), np.float32)))


def test_fit3d_prior_start_is_a_no_op_without_kernel_centres(model):
    """init_theta_from_prior on a model whose θ has no kernel prior (a random one) starts at θ_avg, bit for bit."""
    pos, _, _ = perm.default_head().sample_roots(200, seed=8)
    theta, beta = model.sample(31, truncation=0.8)
    target = model.generate(theta, beta, pos, filter=False).strands
    a = model.fit3d(target, warmup_steps=0, steps=0)
    b = model.fit3d(target, warmup_steps=0, steps=0, init_theta_from_prior=True)
    np.testing.assert_array_equal(a.theta, b.theta)
    assert a.initial_position_error == b.initial_position_error


def test_the_image_fit_prior_start_is_a_no_op_without_kernel_centres(model):
    """fit_image's init_theta_from_prior on a model without a kernel θ prior starts at θ_avg, bit for bit."""
    roots = np.ascontiguousarray(perm.default_head().sample_roots(300, 8)[0], np.float32)
    cam = perm.Camera.look_at([0.25, -0.75, 0.05], [0, 0, -0.03], [0, 0, 1], 32.0, 64, 64)
    theta, beta = model.sample(31, truncation=0.8)
    hair = model.generate(theta, beta, roots, filter=False).strands
    mask = (np.asarray(perm.fit.rasterize(hair, cam)["alpha"]) > 0.5).astype(np.uint8) * 255
    a = model.fit_image(roots, cam, mask=mask, warmup_steps=0, steps=0)
    b = model.fit_image(roots, cam, mask=mask, warmup_steps=0, steps=0, init_theta_from_prior=True)
    np.testing.assert_array_equal(a["theta"], b["theta"])
    assert a["initial"]["total"] == b["initial"]["total"]


def test_cli_fit3d(tmp_path, perm_cli, assets_dir):
    import json
    import subprocess
    run = lambda *a: subprocess.run([perm_cli, *map(str, a)], capture_output=True, text=True)
    head = os.path.join(assets_dir, "head")
    model_path, target = tmp_path / "tiny.safetensors", tmp_path / "target.data"
    assert run("model", "random", "--config", "tiny", "--codec", os.path.join(assets_dir, "models", "codec.safetensors"),
               "--out", model_path).returncode == 0
    assert run("generate", model_path, "--head", head, "--roots", 200, "--seed", 9, "--no-filter",
               "--out", target).returncode == 0
    r = run("fit3d", target, "--model", model_path, "--head", head, "--params", tmp_path / "fit.json",
            "--out", tmp_path / "fit.data", "--warmup", 5, "--steps", 10, "--noise", 0, "--texture-weight", 0.5)
    assert r.returncode == 0, r.stderr
    p = json.loads((tmp_path / "fit.json").read_text())
    assert len(p["theta"]) == p["theta_shape"][0] * p["theta_shape"][1] and p["position_error_m"] > 0
    assert p["options"]["noise"] == 0 and p["options"]["texture_weight"] == 0.5 and p["options"]["steps"] == 10
    assert 0 <= p["best_step"] <= 15
    r = run("fit3d", target, "--model", model_path, "--head", head, "--params", tmp_path / "bad.json", "--noise", -1)
    assert r.returncode == 1 and "noise" in r.stderr and not (tmp_path / "bad.json").exists()
    assert perm.io.read_hair(str(tmp_path / "fit.data")).num_strands == 200
    r = run("fit3d", tmp_path / "nope.data", "--model", model_path, "--head", head, "--params", tmp_path / "x.json")
    assert r.returncode == 1 and "perm: error:" in r.stderr


def test_cli_fit_image_with_a_model(tmp_path, perm_cli, assets_dir):
    import json
    import subprocess
    run = lambda *a: subprocess.run([perm_cli, *map(str, a)], capture_output=True, text=True, timeout=300)
    model_path = tmp_path / "tiny.safetensors"
    assert run("model", "random", "--config", "tiny", "--codec", os.path.join(assets_dir, "models", "codec.safetensors"),
               "--out", model_path).returncode == 0
    cam, hair, cond = tmp_path / "cam.json", tmp_path / "hair.ply", tmp_path / "cond"
    assert run("camera", "--width", 64, "--height", 64, "--out", cam).returncode == 0
    assert run("groom", "sample", "--seed", 3, "--family", "bob", "--roots", 500, "--points", 32, "--out", hair).returncode == 0
    assert run("render-conditions", hair, "--camera", cam, "--out", cond).returncode == 0
    r = run("fit-image", cond / "lines.png", "--mask", cond / "mask.png", "--camera", cam, "--model", model_path,
            "--roots", 300, "--warmup", 2, "--iterations", 4, "--out", tmp_path / "fit.ply",
            "--params", tmp_path / "fit.json", "--overlay", tmp_path / "overlay.png")
    assert r.returncode == 0, r.stderr
    p = json.loads((tmp_path / "fit.json").read_text())
    assert len(p["beta"]) == p["beta_shape"][0] * p["beta_shape"][1] and 0 <= p["iou"] <= 1
    assert (tmp_path / "overlay.png").stat().st_size > 100
    r = run("fit-image", cond / "lines.png", "--mask", cond / "mask.png", "--camera", cam, "--model", model_path,
            "--init", hair, "--out", tmp_path / "x.ply")
    assert r.returncode == 1 and "exactly one of --model" in r.stderr


def _numpy_resample(strand, n):
    """Arc-length resampling of one polyline (P, 3) to n points, in float64 (an independent reference)."""
    p = np.asarray(strand, np.float64)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(t, cum, p[:, d]) for d in range(3)], 1)


def test_generate_points_is_one_strand_per_root_resampled_and_written_in_place():
    shipped = perm.Model.load(perm.default_model_path())
    head = perm.default_head()
    r = np.ascontiguousarray(head.sample_roots(1500, 3)[0], np.float32)
    theta, beta = shipped.sample(seed=4, truncation=1.0)
    full = shipped.generate(theta, beta, r)
    kept = np.asarray(full.kept)
    strands = np.asarray(full.strands.points, np.float32).reshape(len(kept), 100, 3)
    P = 24
    pts, report = shipped.generate_points(theta, beta, r, P)
    assert pts.shape == (len(r), P, 3) and pts.dtype == np.float32
    assert report["kept"] == len(kept) and report["roots"] == len(r)
    dropped = np.setdiff1d(np.arange(len(r)), kept)
    assert len(dropped) > 0, "this seed must drop some strands (bald or short) to test the collapse"
    np.testing.assert_array_equal(pts[dropped], np.repeat(r[dropped][:, None], P, 1))
    for j in range(0, len(kept), 97):
        np.testing.assert_allclose(pts[kept[j]], _numpy_resample(strands[j], P), atol=2e-6)
    # 100 points: the decoded strands themselves; an out buffer is written in place and returned.
    buf = np.empty((len(r) * 100, 3), np.float32)
    same, _ = shipped.generate_points(theta, beta, r, 100, out=buf)
    assert same is buf or np.shares_memory(same, buf)
    np.testing.assert_array_equal(buf.reshape(len(r), 100, 3)[kept], strands)
    # Smoothing: the kept strands from their first k coefficients (the codec's encode of them, truncated).
    smooth, _ = shipped.generate_points(theta, beta, r, 100, coeffs=6)
    c = np.asarray(shipped.codec.encode(full.strands), np.float32)[:, :6]
    ref = np.asarray(shipped.codec.decode(np.ascontiguousarray(c), np.ascontiguousarray(strands[:, 0])).points)
    np.testing.assert_allclose(smooth[kept], ref.reshape(len(kept), 100, 3), atol=2e-5)
    with pytest.raises(ValueError, match="shape"):
        shipped.generate_points(theta, beta, r, P, out=np.empty((10, 3), np.float32))
    with pytest.raises(ValueError, match="float32"):
        shipped.generate_points(theta, beta, r, P, out=np.empty((len(r) * P, 3), np.float64))
    with pytest.raises(ValueError, match="points per strand"):
        shipped.generate_points(theta, beta, r, 1)


def test_openmp_waits_passively_in_the_cli_and_the_package_unless_the_user_chose(perm_cli):
    # libgomp reads OMP_WAIT_POLICY once, when it loads: the CLI restarts itself with it set, the package sets
    # it before loading the extension. The spin count libgomp reports is the proof (0 = passive).
    import subprocess
    import sys
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    out = subprocess.run([perm_cli, "info", "--system"], env=env, capture_output=True, text=True, check=True).stdout
    assert "openmp waits: passive (spin count 0)" in out, out
    active = subprocess.run([perm_cli, "info", "--system"], env=dict(env, OMP_WAIT_POLICY="ACTIVE"),
                            capture_output=True, text=True, check=True).stdout
    assert "openmp waits: spin" in active, active
    code = "import perm; i = perm.system_info(); print(i['omp_spin_count'], i['usable_cpus'])"
    spins, cpus = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                                 check=True).stdout.split()
    assert int(spins) == 0
    assert 1 <= int(cpus) <= len(os.sched_getaffinity(0))
