"""perm.params (our .json and the official .npz parameter files: round trips, frame conversion, bad files)
and perm.Model.fit_image (single-view fit of theta, beta from Python: improves the mask, progress, cancel,
errors before long work). Tiny random model: fast."""
import json
import os
import threading

import numpy as np
import pytest

import perm
from perm import params as pp


@pytest.fixture(scope="module")
def model():
    return perm.Model.random("tiny", seed=3)  # the shipped codec


@pytest.fixture(scope="module")
def roots():
    return perm.default_head().sample_roots(300, seed=5)[0]


@pytest.fixture()
def sample(model, roots):
    theta, beta = model.sample(4, truncation=0.7)
    return pp.from_model(model, theta, beta, roots, theta_seed=4, beta_seed=4, root_seed=5, truncation=0.7)


# ---- frames ----
def test_frame_conversion_exact_on_known_points():
    ours = np.array([[0.0, 0.0, 0.1], [0.0, -0.1, 0.0], [0.05, 0.0, 0.0], [0.01, 0.02, 0.03]], np.float32)
    # our +Z (up) is official +Y; our -Y (face) is official +Z; x stays; metres -> cm.
    want = np.array([[0, 10, 0], [0, 0, 10], [5, 0, 0], [1, 3, -2]], np.float32)
    np.testing.assert_allclose(pp.official_from_ours(ours), want, atol=1e-6)
    np.testing.assert_allclose(pp.ours_from_official(want), ours, atol=1e-8)
    # A proper rotation (det +1) times 100.
    basis = pp.official_from_ours(np.eye(3, dtype=np.float32)) / 100
    assert abs(np.linalg.det(basis) - 1.0) < 1e-6


# ---- ours ----
def test_json_round_trip_is_exact_and_keeps_identity(tmp_path, model, sample):
    path = str(tmp_path / "p.json")
    pp.save(path, sample, model)
    back = pp.load(path, model)
    for k in ("theta", "beta", "roots"):
        assert np.array_equal(getattr(back, k), getattr(sample, k)), k
    assert (back.theta_seed, back.beta_seed, back.root_seed, back.truncation) == (4, 4, 5, 0.7)
    assert back.config == "tiny" and back.model_id == sample.model_id and len(back.model_id["sha256"]) == 64
    d = json.load(open(path))
    assert d["frame"] == "blender" and d["theta_shape"] == [model.theta_ws, model.w_dim]
    assert d["roots_shape"] == [300, 3]


def test_model_identity_names_the_config_and_hashes_the_file(tmp_path, model):
    a = pp.model_identity(model)
    assert a["config"] == "tiny" and a["of"] == "config+metadata" and pp.model_identity(model) == a  # stable
    model.save(str(tmp_path / "a.safetensors"))
    perm.Model.random("tiny", seed=4).save(str(tmp_path / "b.safetensors"))
    fa = pp.model_identity(model, str(tmp_path / "a.safetensors"))
    fb = pp.model_identity(model, str(tmp_path / "b.safetensors"))
    assert fa["of"] == "file" and fa["sha256"] != fb["sha256"], "other weights, other identity"


def test_reads_the_cli_json(tmp_path, model):
    # What perm generate --params writes (cli_latents.h): no roots, 'model' a path, 'seed', 'truncation'.
    theta, beta = model.sample(2)
    d = {"model": "/x/m.safetensors", "seed": 2, "truncation": 1.0, "shared_draw": False, "config": "tiny",
         "theta": theta.ravel().tolist(), "theta_shape": list(theta.shape), "beta": beta.ravel().tolist(),
         "beta_shape": list(beta.shape), "frame": "blender", "position_error_m": 0.01}
    path = tmp_path / "cli.json"
    path.write_text(json.dumps(d))
    p = pp.load(str(path), model)
    assert np.array_equal(p.theta, theta) and p.roots is None and p.theta_seed == 2 and p.model == "/x/m.safetensors"
    assert p.extra["position_error_m"] == 0.01 and p.extra["shared_draw"] is False
    pp.save(str(tmp_path / "again.json"), p)
    assert json.load(open(tmp_path / "again.json"))["position_error_m"] == 0.01  # extra keys survive


@pytest.mark.parametrize("change, message", [
    (lambda d: d.pop("theta"), "theta: missing"),
    (lambda d: d.pop("beta_shape"), "beta_shape: missing"),
    (lambda d: d.update(theta_shape=[3, 5]), "theta"),
    (lambda d: d.update(frame="perm"), "frame"),
    (lambda d: d.update(units="cm"), "units"),
    (lambda d: d["beta"].__setitem__(3, float("nan")), "beta: expected finite"),
    (lambda d: d.update(roots=[0.0, 0.1]), "roots"),
    (lambda d: d.update(roots=[10.0, 5.0, 3.0], roots_shape=[1, 3]), "roots: expected metres"),
    (lambda d: d.update(theta_seed=-1), "theta_seed"),
    (lambda d: d.update(truncation="a"), "truncation"),
])
def test_bad_json_files_name_the_key(tmp_path, model, sample, change, message):
    path = str(tmp_path / "p.json")
    pp.save(path, sample)
    d = json.load(open(path))
    d["beta"] = list(d["beta"])
    change(d)
    open(path, "w").write(json.dumps(d))  # NaN is written as the bare word NaN, which json reads
    with pytest.raises(ValueError, match=message) as e:
        pp.load(path, model)
    assert path in str(e.value)


def test_not_json_and_wrong_model_shape(tmp_path, model, sample):
    bad = tmp_path / "bad.json"
    bad.write_bytes(b"\x89PNG not json")
    with pytest.raises(ValueError, match="not a JSON"):
        pp.load(str(bad))
    wrong = pp.Params(theta=np.zeros((model.theta_ws + 1, model.w_dim), np.float32), beta=sample.beta)
    with pytest.raises(ValueError, match=r"theta: expected shape \[%d, %d\]" % (model.theta_ws, model.w_dim)):
        pp.validate(wrong, model)


# ---- official ----
def test_official_round_trip_converts_roots_to_cm(tmp_path, model, sample):
    path = str(tmp_path / "official.npz")
    pp.save(path, sample, model)
    with np.load(path) as z:
        assert set(z.files) == {"theta", "beta", "roots"}
        np.testing.assert_array_equal(z["theta"], sample.theta)
        r = z["roots"]
    # Roots on our head are 7-15 cm from the centre in the official frame; official y (up) = 100 * our z.
    np.testing.assert_allclose(r[:, 1], 100 * sample.roots[:, 2], rtol=1e-6)
    np.testing.assert_allclose(r[:, 2], -100 * sample.roots[:, 1], rtol=1e-6)
    back = pp.load(path, model)
    assert np.array_equal(back.theta, sample.theta) and np.array_equal(back.beta, sample.beta)
    np.testing.assert_allclose(back.roots, sample.roots, atol=1e-7)
    assert back.theta_space == "w+" and back.note == ""


def test_official_random_sample_layout(tmp_path, model):
    z = np.random.default_rng(0).standard_normal(model.z_dim).astype(np.float32)
    w = np.random.default_rng(1).standard_normal(model.w_dim).astype(np.float32)
    path = str(tmp_path / "sample.npz")
    np.savez(path, theta=z, beta=w)
    p = pp.load(path, model)
    assert p.theta_space == "z" and p.beta_space == "w" and p.roots is None
    assert "roots come from elsewhere" in p.note
    th, be = pp.wplus(p, model)
    assert th.shape == (model.theta_ws, model.w_dim) and be.shape == (model.beta_ws, model.w_dim)
    np.testing.assert_allclose(th[0], model.map(z[None])[0], rtol=1e-6)
    assert np.array_equal(be[-1], w)
    p.truncation = 0.5  # truncated toward theta_avg
    th5, _ = pp.wplus(p, model)
    avg = model.theta_avg()
    np.testing.assert_allclose(th5[0], avg[0] + 0.5 * (th[0] - avg[0]), rtol=1e-5, atol=1e-6)


def test_bad_npz_files_name_the_key(tmp_path, model):
    t = np.zeros((model.theta_ws, model.w_dim), np.float32)
    b = np.zeros((model.beta_ws, model.w_dim), np.float32)
    cases = {
        "nobeta.npz": dict(theta=t),
        "shape.npz": dict(theta=np.zeros((5, 7), np.float32), beta=b),
        "nan.npz": dict(theta=t, beta=np.full_like(b, np.nan)),
        "roots.npz": dict(theta=t, beta=b, roots=np.zeros((4, 2), np.float32)),
        "mixed.npz": dict(theta=t, beta=np.zeros(model.w_dim, np.float32)),
    }
    keys = {"nobeta.npz": "beta: missing", "shape.npz": "theta: expected shape", "nan.npz": "beta: expected finite",
            "roots.npz": "roots: expected", "mixed.npz": "both W"}
    for name, arrays in cases.items():
        path = str(tmp_path / name)
        np.savez(path, **arrays)
        with pytest.raises(ValueError, match=keys[name]):
            pp.load(path, model)
    notzip = tmp_path / "fake.npz"
    notzip.write_text("theta beta")
    with pytest.raises(ValueError, match="not an .npz"):
        pp.load(str(notzip))
    with pytest.raises(ValueError, match="unknown parameter file type"):
        pp.load(str(tmp_path / "x.txt"))


# ---- perm.Model.fit_image ----
@pytest.fixture(scope="module")
def view(model, roots):
    """A camera on the front of the head and a target mask: the hair of other latents seen by it."""
    cam = perm.Camera.look_at([0.0, -0.75, 0.05], [0.0, 0.0, 0.05], [0, 0, 1], 32.0, 96, 96)
    theta, beta = model.sample(11, truncation=1.0)
    out = model.generate(theta, beta, roots)
    cond = perm.fit.render_conditions(out.strands, cam, radius_px=1.5, head=perm.default_head())
    assert (cond["mask"] > 127).sum() > 50
    return cam, cond


def test_fit_image_lowers_the_loss_and_reports(model, roots, view):
    cam, cond = view
    calls = []
    # sdf=False: the head's SDF grid is built on first use (half a minute on a loaded machine).
    # Mostly theta-only steps: a joint step also runs D's backward (seconds on a loaded machine).
    r = model.fit_image(roots, cam, None, cond["mask"], warmup_steps=7, steps=2, learning_rate=0.05,
                        sdf=False, progress=lambda s, n, t: calls.append((s, n, t["total"])))
    assert [c[0] for c in calls] == list(range(1, 10)) and all(c[1] == 9 for c in calls)
    assert r["best"]["total"] <= r["initial"]["total"] and not r["cancelled"]
    assert r["best"]["total"] < r["initial"]["total"], "nine Adam steps should lower the image loss"
    assert r["theta"].shape == (model.theta_ws, model.w_dim) and r["beta"].shape == (model.beta_ws, model.w_dim)
    assert r["points"].shape == (r["strands"].num_points, 3) and r["offsets"][-1] == r["strands"].num_points
    assert 0 <= r["best_step"] <= 9 and r["seconds"] > 0 and len(r["history"]) == 9
    # The returned latents reproduce the reported best loss's strands.
    again = model.generate(r["theta"], r["beta"], roots)
    assert again.strands.num_points == r["strands"].num_points


def test_fit_image_progress_false_and_cancel_event_stop_early(model, roots, view):
    cam, cond = view
    r = model.fit_image(roots, cam, None, cond["mask"], warmup_steps=5, steps=20, sdf=False,
                        progress=lambda s, n, t: s < 2)
    assert r["cancelled"] and len(r["history"]) == 2
    ev = threading.Event()
    ev.set()
    r2 = model.fit_image(roots, cam, None, cond["mask"], warmup_steps=5, steps=20, sdf=False, cancel=ev)
    assert r2["cancelled"] and len(r2["history"]) == 1


def test_fit_image_checks_inputs_before_long_work(model, roots, view):
    cam, cond = view
    m = cond["mask"]
    grey = np.full(m.shape, 128, np.uint8)
    with pytest.raises(ValueError, match="mask"):
        model.fit_image(roots, cam, grey, m[:50], steps=1000)
    with pytest.raises(ValueError, match="mask"):
        model.fit_image(roots, cam, None, np.zeros_like(m), steps=1000)
    away = perm.Camera.look_at([0.0, -0.75, 0.05], [0.0, -2.0, 0.05], [0, 0, 1], 32.0, 96, 96)
    with pytest.raises(ValueError, match="looks away|outside"):
        model.fit_image(roots, away, None, m, steps=1000)
    with pytest.raises(ValueError, match="theta"):
        model.fit_image(roots, cam, None, m, steps=1, sdf=False, theta0=np.zeros((3, 5), np.float32))
    with pytest.raises(TypeError, match="image"):
        model.fit_image(roots, cam, np.zeros((96, 96), np.float32), m, steps=1)
    with pytest.raises(ValueError, match="roots"):
        model.fit_image(np.full((3, 3), np.nan, np.float32), cam, None, m, steps=1)


def _npz_with_header(path, shape, descr="<f4", payload=64):
    import struct
    import zipfile
    hd = "{'descr': '%s', 'fortran_order': False, 'shape': %s, }" % (descr, repr(tuple(shape)))
    hd = hd + " " * (118 - len(hd)) + "\n"
    npy = b"\x93NUMPY\x01\x00" + struct.pack("<H", len(hd)) + hd.encode() + b"\0" * payload
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("theta.npy", npy)
        z.writestr("beta.npy", npy)


def test_official_npz_sizes_are_checked_before_allocating(tmp_path):
    # a 600-byte archive declaring 2^40 floats: a ValueError naming the array, not numpy's MemoryError
    big = str(tmp_path / "big.npz")
    _npz_with_header(big, (1 << 40,))
    with pytest.raises(ValueError, match=r"big.npz: theta: declares shape \[1099511627776\] .* but holds 64 bytes"):
        pp.import_official(big)
    # a declared shape larger than the stored bytes (truncated member) is named too
    short = str(tmp_path / "short.npz")
    _npz_with_header(short, (8, 512))
    with pytest.raises(ValueError, match=r"short.npz: theta: declares shape \[8, 512\]"):
        pp.import_official(short)
    # object arrays are never unpickled
    obj = str(tmp_path / "obj.npz")
    _npz_with_header(obj, (2,), descr="|O")
    with pytest.raises(ValueError, match="object arrays"):
        pp.import_official(obj)


def test_official_export_never_follows_a_symlink_or_leaves_a_temp(tmp_path, model, sample):
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    out = tmp_path / "p.npz"
    os.symlink(victim, str(tmp_path / "p.tmp.npz"))  # the old predictable temp name
    pp.export_official(str(out), sample)
    assert victim.read_text() == "precious"
    assert sorted(os.listdir(tmp_path)) == ["p.npz", "p.tmp.npz", "victim.txt"]
    back = pp.import_official(str(out))
    np.testing.assert_array_equal(back.theta, sample.theta)
