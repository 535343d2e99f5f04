"""CI check of the network trainers end to end: `perm train all --config tiny` with a few dozen steps of each
trainer writes a model file that perm.Model loads and that generates strands; the supervised losses fall;
bad inputs fail fast with a message naming the problem."""
import csv
import json
import os
import pathlib
import subprocess
import time

import numpy as np
import pytest

import perm

STEPS = 30
SCRIPTS = pathlib.Path(__file__).resolve().parents[2] / "scripts"


def read_losses(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows, f"{path}: no rows"
    return rows


def assert_refused(perm_cli, command, src, dst, cases):
    """Each (extra args, message) of `perm model COMMAND SRC DST` fails naming the problem; nothing is written."""
    stamps = (src.stat().st_mtime_ns, dst.stat().st_mtime_ns)
    for extra, msg in cases:
        r = subprocess.run([perm_cli, "model", command, str(src), str(dst)] + extra,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode != 0 and msg in r.stderr, (extra, r.stderr)
    assert (src.stat().st_mtime_ns, dst.stat().st_mtime_ns) == stamps  # nothing was overwritten


@pytest.fixture(scope="module")
def trained(perm_cli, tmp_path_factory):
    out = tmp_path_factory.mktemp("train_all")
    cmd = [perm_cli, "train", "all", "--config", "tiny", "--out", str(out), "--pool", "1",
           "--steps-guide", str(STEPS), "--steps-superres", str(STEPS), "--steps-vae", str(STEPS),
           "--threads", "2"]
    t0 = time.time()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"perm train all failed:\n{r.stdout}\n{r.stderr}"
    return out, r, time.time() - t0


def test_train_all_tiny_writes_a_loadable_model_that_generates(trained, perm_cli):
    out, r, _ = trained
    path = out / "perm_tiny.safetensors"
    assert path.is_file(), r.stdout
    m = perm.Model.load(str(path))
    assert m.name == "tiny"
    meta = m.metadata
    assert meta["source"] == "trained by perm train"
    assert "own data" in meta["licence"]
    metrics = json.loads(meta["metrics"])
    assert metrics["held_out_styles"] == 8
    assert 0 < metrics["superres_position_error_mm"] < 1000 and 0 < metrics["vae_position_error_mm"] < 1000
    training = json.loads(meta["training"])
    assert training["steps"] == {"guide": STEPS, "superres": STEPS, "vae": STEPS}
    assert isinstance(training["groom_engine"], int) and training["groom_engine"] >= 1, training
    # The β prior is fitted after the VAE (one pool style: its own posterior), and sampling draws from it.
    assert training["beta_prior"]["styles"] == 1, training
    prior = m.beta_prior()
    assert prior is not None
    mean, axes = prior
    assert mean.shape == (m.w_dim,) and axes.shape == (m.w_dim, m.w_dim)
    # β = mean + z @ axes with z ~ N(0, I): the coordinates of 400 sampled β are standard normal.
    betas = np.stack([np.asarray(m.sample_beta(s))[0] for s in range(400)])
    z = np.linalg.solve(axes.T.astype(np.float64), (betas - mean).T).T
    assert abs(z.mean()) < 0.05 and abs(z.std() - 1) < 0.05, (z.mean(), z.std())
    info = subprocess.run([perm_cli, "model", "info", str(path)], capture_output=True, text=True)
    assert f"beta prior: {m.w_dim} principal axes" in info.stdout, info.stdout
    theta, beta = m.sample(4, truncation=0.7)
    roots, _, _ = perm.default_head().sample_roots(300, seed=1)
    res = m.generate(theta, beta, roots, filter=False)
    pts = np.asarray(res.strands.points)
    assert pts.shape == (300 * 100, 3)
    assert np.isfinite(pts).all()
    # Strands leave the scalp: not all collapsed onto their roots.
    assert np.abs(pts.reshape(300, 100, 3)[:, -1] - roots).max() > 1e-3


def test_supervised_losses_fall_and_logs_are_complete(trained):
    out, _, _ = trained
    for name in ("superres", "vae", "guide"):
        rows = read_losses(out / "checkpoints" / f"{name}_losses.csv")
        assert [int(r["step"]) for r in rows] == list(range(1, STEPS + 1)), name
    for name in ("superres", "vae"):
        loss = np.array([float(r["loss"]) for r in read_losses(out / "checkpoints" / f"{name}_losses.csv")])
        assert loss[-5:].mean() < loss[:5].mean(), f"{name}: loss did not fall ({loss[:5].mean()} -> {loss[-5:].mean()})"


def test_rerun_resumes_from_the_checkpoints(perm_cli, trained):
    out, _, _ = trained
    before = (out / "perm_tiny.safetensors").stat().st_mtime_ns
    cmd = [perm_cli, "train", "all", "--config", "tiny", "--out", str(out), "--pool", "1",
           "--steps-guide", str(STEPS), "--steps-superres", str(STEPS), "--steps-vae", str(STEPS)]
    t0 = time.time()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    # Nothing left to train: every trainer starts and ends at its last checkpoint.
    assert f"steps {STEPS}..{STEPS}" in r.stdout, r.stdout
    assert (out / "perm_tiny.safetensors").stat().st_mtime_ns >= before
    # The re-assembled model still carries the whole training history (from the loss logs).
    training = json.loads(perm.Model.load(str(out / "perm_tiny.safetensors")).metadata["training"])
    for name in ("superres", "vae", "guide"):
        assert training[name]["logged_steps"] == STEPS, training[name]
        assert training[name]["training_seconds"] > 0, training[name]
        assert np.isfinite(training[name]["final_" + ("loss_g" if name == "guide" else "loss")]), training[name]
    assert "final_pen" in training["guide"], training["guide"]


def test_probe_script_assembles_and_evaluates_one_guide_checkpoint(perm_cli, trained, tmp_path):
    out, _, _ = trained
    model_before = (out / "perm_tiny.safetensors").stat().st_mtime_ns
    env = dict(os.environ, PERM_CLI=perm_cli, PERM_PROBE_HELD_OUT="4", PERM_PROBE_SAMPLES="4")
    probe = tmp_path / "probe"
    r = subprocess.run(["bash", str(SCRIPTS / "probe_model.sh"), str(out), str(STEPS), str(probe), "tiny"],
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"G {STEPS}, F {STEPS}, VAE {STEPS} steps" in r.stdout, r.stdout
    report = json.loads((probe / "eval.json").read_text())
    assert report["config"] == "tiny" and report["held_out_styles"] == 4
    assert "upright_rate" in report["samples"][0]["artefacts"]
    training = json.loads(perm.Model.load(str(probe / "perm_tiny.safetensors")).metadata["training"])
    assert training["steps"]["guide"] == STEPS and training["guide"]["logged_steps"] == STEPS
    # The run itself is left as it was.
    assert (out / "perm_tiny.safetensors").stat().st_mtime_ns == model_before
    # A step without a checkpoint is named.
    r = subprocess.run(["bash", str(SCRIPTS / "probe_model.sh"), str(out), "7", str(tmp_path / "p7"), "tiny"],
                       env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "no guide_00000007.safetensors" in r.stderr, r.stderr


def test_set_guide_records_the_checkpoint_and_names_no_machine_path(perm_cli, trained, tmp_path):
    """`perm model set-guide` puts a guide checkpoint's G into a model and says so in the training record: the
    checkpoint, its step, its run's loss log cut at that step (a run that went on after it); the other
    trainers' records stay, and the codec is named by its file name only, not by a path of the training machine."""
    out, _, _ = trained
    src = perm.Model.load(str(out / "perm_tiny.safetensors"))
    before = dict(src.metadata)
    with_path = tmp_path / "with_path.safetensors"  # as models written before `perm train` named the file only
    src.save(str(with_path), {"codec": "/home/someone/run/codec.safetensors"})
    ck = tmp_path / "ck"
    ck.mkdir()
    name = "guide_%08d.safetensors" % STEPS
    (ck / name).write_bytes((out / "checkpoints" / name).read_bytes())
    rows = (out / "checkpoints" / "guide_losses.csv").read_text().splitlines()
    width = len(rows[0].split(","))
    later = [",".join([str(STEPS + i)] + ["1000"] * (width - 2) + ["1.0"]) for i in (1, 2, 3)]
    (ck / "guide_losses.csv").write_text("\n".join(rows + later) + "\n")
    dst = tmp_path / "set.safetensors"
    r = subprocess.run([perm_cli, "model", "set-guide", str(with_path), str(ck / name), str(dst)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    meta = perm.Model.load(str(dst)).metadata
    assert meta["codec"] == "codec.safetensors", meta["codec"]
    assert "set-guide" in meta["source"], meta["source"]
    tr, tr0 = json.loads(meta["training"]), json.loads(before["training"])
    g = tr["guide"]
    assert g["checkpoint"] == name and g["step"] == STEPS and tr["steps"]["guide"] == STEPS, g
    assert g["logged_steps"] == STEPS, g  # the rows after the checkpoint's step are left out ...
    assert g["final_loss_g"] < 100 and g["final_loss_g"] == pytest.approx(tr0["guide"]["final_loss_g"]), g  # ... and their 1000s
    assert tr["superres"] == tr0["superres"] and tr["vae"] == tr0["vae"]
    # convert names the codec by its file name too
    conv = tmp_path / "conv.safetensors"
    r = subprocess.run([perm_cli, "model", "convert", str(with_path), str(conv)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert perm.Model.load(str(conv)).metadata["codec"] == "codec.safetensors"


def test_bad_inputs_fail_fast(perm_cli, tmp_path):
    base = [perm_cli, "train", "all", "--config", "tiny", "--pool", "2"]
    blocker = tmp_path / "file"
    blocker.write_text("x")
    cases = [
        (base + ["--out", str(tmp_path / "a"), "--steps-guide", "0"], "must be >= 1"),
        (base + ["--out", str(blocker / "sub")], "cannot create"),
        (base + ["--out", str(tmp_path / "b"), "--codec", str(tmp_path / "missing.safetensors")], "missing.safetensors"),
        ([perm_cli, "train", "all", "--config", "huge", "--out", str(tmp_path / "c")], "huge"),
        (base + ["--out", str(tmp_path / "d"), "--vae-spectral-weight", "-1"], "--vae-spectral-weight"),
        (base + ["--out", str(tmp_path / "e"), "--vae-l1-weight", "-1"], "--vae-l1-weight"),
        (base + ["--out", str(tmp_path / "f"), "--theta-prior-space", "q"], "--theta-prior-space must be"),
        (base + ["--out", str(tmp_path / "g"), "--theta-prior-styles", "4", "--theta-prior-bandwidth", "-1"],
         "bandwidth must be"),
        (base + ["--out", str(tmp_path / "h"), "--theta-rejection-share", "0.1", "--theta-rejection-shrink", "2"],
         "shrink must be in (0, 1]"),
    ]
    for cmd, msg in cases:
        t0 = time.time()
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        assert r.returncode != 0, cmd
        assert msg in r.stderr, f"{cmd}: {r.stderr}"
        assert time.time() - t0 < 10, f"{cmd}: took {time.time() - t0:.1f} s to fail"


def test_python_train_all_returns_losses_and_refuses_bad_inputs(tmp_path):
    with pytest.raises(ValueError, match="must be >= 1"):
        perm.train.train_all("tiny", str(tmp_path / "bad"), steps_vae=0)
    r = perm.train.train_all("tiny", str(tmp_path / "ok"), steps_guide=4, steps_superres=4, steps_vae=4, pool=1)
    assert [t["trainer"] for t in r["results"]] == ["superres", "vae", "guide"]
    for t in r["results"]:
        assert t["losses"].shape == (4, len(t["loss_names"])) and np.isfinite(t["losses"]).all()
    assert perm.Model.load(r["model_path"]).name == "tiny"


def test_fit_beta_prior_refits_only_the_prior_and_refuses_bad_inputs(perm_cli, trained, tmp_path):
    out, _, _ = trained
    src = out / "perm_tiny.safetensors"
    before = src.stat().st_mtime_ns
    dst = tmp_path / "mix.safetensors"
    pool = tmp_path / "pool"
    r = subprocess.run([perm_cli, "model", "fit-beta-prior", str(src), str(dst), "--pool-dir", str(pool),
                        "--pool", "3", "--components", "2", "--threads", "2"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert src.stat().st_mtime_ns == before  # the input is left as it was
    a, b = perm.Model.load(str(src)), perm.Model.load(str(dst))
    means, axes = b.beta_prior()
    w = b.beta_prior_weights()
    assert means.shape == (2, b.w_dim) and axes.shape == (2, b.w_dim, b.w_dim), (means.shape, axes.shape)
    assert w.shape == (2,) and abs(float(w.sum()) - 1) < 1e-6 and (w > 0).all(), w
    # 3 styles in 2 clusters: the weights are 1/3 and 2/3.
    assert sorted(np.round(w * 3).astype(int).tolist()) == [1, 2], w
    training = json.loads(b.metadata["training"])
    assert training["beta_prior"]["styles"] == 3 and training["beta_prior"]["mixture_components"] == 2, training
    assert training["steps"] == json.loads(a.metadata["training"])["steps"]  # the rest of the record is kept
    # --weights same (the default) keeps the input's weight dtype, F32 here and F16 from a converted file.
    assert b.metadata["weights_dtype"] == a.metadata["weights_dtype"] == "F32"
    half = tmp_path / "half.safetensors"
    r = subprocess.run([perm_cli, "model", "convert", str(src), str(half), "--weights", "f16"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([perm_cli, "model", "fit-beta-prior", str(half), str(tmp_path / "half_mix.safetensors"),
                        "--pool-dir", str(pool), "--pool", "3"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert perm.Model.load(str(tmp_path / "half_mix.safetensors")).metadata["weights_dtype"] == "F16"
    info = subprocess.run([perm_cli, "model", "info", str(dst)], capture_output=True, text=True)
    assert "a mixture of 2 Gaussians" in info.stdout, info.stdout
    # Only β sampling changed: the same θ grows the same guides; a random β lies near one of the two means.
    theta = a.sample_theta(3)
    roots, _, _ = perm.default_head().sample_roots(50, seed=2)
    ga = np.asarray(a.generate(theta, a.beta_prior()[0], roots, filter=False).guide_strands.points)
    gb = np.asarray(b.generate(theta, a.beta_prior()[0], roots, filter=False).guide_strands.points)
    assert np.array_equal(ga, gb)
    beta = np.asarray(b.sample_beta(5))[0]
    spread = float(np.sqrt(np.einsum("kij->k", axes ** 2).max()))
    assert min(np.linalg.norm(beta - m) for m in means) < 5 * spread
    cases = [
        (["--pool-dir", str(pool), "--pool", "3"], "exists"),                      # OUT exists, no --force
        ([], "exactly one of --pool-dir and --textures"),
        (["--pool-dir", str(pool), "--textures", str(pool), "--force"], "exactly one of"),
        (["--pool-dir", str(pool), "--components", "0", "--force"], "--components must be in [1, 256]"),
        (["--pool-dir", str(pool), "--weights", "f8", "--force"], "--weights"),
        (["--pool-dir", str(pool), "--posterior-noise", "2", "--force"], "--posterior-noise must be in [0, 1]"),
    ]
    stamp = dst.stat().st_mtime_ns
    assert_refused(perm_cli, "fit-beta-prior", src, dst, cases)
    r = subprocess.run([perm_cli, "model", "fit-beta-prior", str(src), str(src), "--pool-dir", str(pool)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "OUT is the input file" in r.stderr, r.stderr
    assert dst.stat().st_mtime_ns == stamp and src.stat().st_mtime_ns == before  # nothing was overwritten


def test_fit_theta_prior_samples_theta_from_the_inverted_styles(perm_cli, trained, tmp_path):
    out, _, _ = trained
    src = out / "perm_tiny.safetensors"
    before = src.stat().st_mtime_ns
    dst = tmp_path / "theta.safetensors"
    pool = tmp_path / "pool"
    r = subprocess.run([perm_cli, "model", "fit-theta-prior", str(src), str(dst), "--pool-dir", str(pool),
                        "--pool", "4", "--styles", "4", "--steps", "40", "--threads", "2"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert src.stat().st_mtime_ns == before
    a, b = perm.Model.load(str(src)), perm.Model.load(str(dst))
    assert a.theta_prior() is None
    mean, axes = b.theta_prior()
    assert mean.shape == (b.theta_ws, b.w_dim) and axes.shape[1:] == (b.theta_ws, b.w_dim), (mean.shape, axes.shape)
    assert 1 <= axes.shape[0] <= 3  # 4 styles: at most 3 axes
    rec = json.loads(b.metadata["training"])["theta_prior"]
    assert rec["styles"] == 4 and rec["steps"] == 40 and rec["space"] == "w+", rec
    assert b.theta_prior_space() == "w+"
    assert rec["guide_error"] < rec["guide_error_start"], rec  # the inversions moved toward the styles' guides
    assert rec["penetration_weight"] == 10 and rec["penetration"] >= 0, rec  # the head's penetration term is on
    assert json.loads(b.metadata["training"])["steps"] == json.loads(a.metadata["training"])["steps"]
    # θ = mean + ψ·z[:k] @ axes: every sample lies in the axes' span around the mean, ψ scales its offset.
    k = axes.shape[0]
    basis = axes.reshape(k, -1).T
    for seed in (0, 1, 2):
        t1 = np.asarray(b.sample_theta(seed)) - mean
        t5 = np.asarray(b.sample_theta(seed, truncation=0.5)) - mean
        coef, *_ = np.linalg.lstsq(basis, t1.ravel(), rcond=None)
        assert np.abs(basis @ coef - t1.ravel()).max() < 1e-4 * (1 + np.abs(t1).max())
        np.testing.assert_allclose(t5, 0.5 * t1, atol=1e-5)
    # G, F and the VAE are untouched: the same (θ, β) grows the same hair.
    theta, beta = a.sample_theta(3), a.sample_beta(3)
    roots, _, _ = perm.default_head().sample_roots(50, seed=2)
    pa = np.asarray(a.generate(theta, beta, roots, filter=False).strands.points)
    pb = np.asarray(b.generate(theta, beta, roots, filter=False).strands.points)
    assert np.array_equal(pa, pb)
    info = subprocess.run([perm_cli, "model", "info", str(dst)], capture_output=True, text=True)
    assert "theta prior: a Gaussian in W+" in info.stdout, info.stdout
    # In Python: remove it (θ through the mapping again) and set one in W.
    b.set_theta_prior(None)
    np.testing.assert_array_equal(b.sample_theta(3), a.sample_theta(3))
    b.set_theta_prior(mean[0], axes[:, 0])
    assert b.theta_prior()[0].shape == (b.w_dim,)
    with pytest.raises(ValueError, match="set_theta_prior: mean must be"):
        b.set_theta_prior(mean, axes[:, 0])
    with pytest.raises(ValueError, match="non-finite"):
        b.set_theta_prior(mean[0], np.full_like(axes[:, 0], np.nan))
    assert b.theta_prior()[0].shape == (b.w_dim,)  # a refused prior changes nothing
    # In Z (--space z) every sample is a mapping output, truncated toward w_avg as published.
    zf = tmp_path / "z.safetensors"
    r = subprocess.run([perm_cli, "model", "fit-theta-prior", str(src), str(zf), "--pool-dir", str(pool),
                        "--pool", "4", "--styles", "4", "--steps", "10", "--space", "z", "--starts", "6"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    zm = perm.Model.load(str(zf))
    zrec = json.loads(zm.metadata["training"])["theta_prior"]
    assert zrec["starts"] == 6 and 0 <= zrec["styles_at_other_starts"] <= 4, zrec
    assert rec["starts"] == 1 and rec["styles_at_other_starts"] == 0, rec
    assert zm.theta_prior_space() == "z" and zm.theta_prior()[0].shape == (zm.z_dim,)
    t = np.asarray(zm.sample_theta(4))
    assert np.allclose(t, t[0]) and t.shape == (zm.theta_ws, zm.w_dim)  # one mapping output on every layer
    np.testing.assert_allclose(np.asarray(zm.sample_theta(4, truncation=0.0)), zm.theta_avg(), atol=1e-5)
    # --remove writes the model without it.
    gone = tmp_path / "gone.safetensors"
    r = subprocess.run([perm_cli, "model", "fit-theta-prior", str(dst), str(gone), "--remove"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert perm.Model.load(str(gone)).theta_prior() is None
    assert "theta_prior" not in json.loads(perm.Model.load(str(gone)).metadata["training"])
    cases = [
        (["--pool-dir", str(pool), "--pool", "4"], "exists"),
        ([], "exactly one of --pool-dir and --textures"),
        (["--pool-dir", str(pool), "--styles", "1", "--force"], "--styles must be >= 2"),
        (["--pool-dir", str(pool), "--steps", "0", "--force"], "--steps must be >= 1"),
        (["--pool-dir", str(pool), "--lr", "-1", "--force"], "--lr must be"),
        (["--pool-dir", str(pool), "--penetration-weight", "-1", "--force"], "--penetration-weight must be"),
        (["--pool-dir", str(pool), "--starts", "0", "--force"], "--starts must be in [1, 4096]"),
        (["--pool-dir", str(pool), "--starts", "5000", "--force"], "--starts must be in [1, 4096]"),
        (["--pool-dir", str(pool), "--space", "q", "--force"], "--space must be w+, w or z"),
        (["--pool-dir", str(pool), "--weights", "f8", "--force"], "--weights"),
    ]
    assert_refused(perm_cli, "fit-theta-prior", src, dst, cases)
    assert src.stat().st_mtime_ns == before


def test_fit_beta_centres_pairs_each_theta_centre_with_a_training_styles_beta(perm_cli, trained, tmp_path):
    out, _, _ = trained
    src = out / "perm_tiny.safetensors"
    pool = tmp_path / "pool"
    kernel = tmp_path / "kernel.safetensors"
    # Refused with the problem named while the model has no kernel θ prior; nothing is written.
    bare = tmp_path / "bare.safetensors"
    r = subprocess.run([perm_cli, "model", "fit-beta-centres", str(src), str(bare), "--pool-dir", str(pool),
                        "--pool", "4"], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "needs a kernel theta prior" in r.stderr, r.stderr
    assert not bare.exists()
    r = subprocess.run([perm_cli, "model", "fit-theta-prior", str(src), str(kernel), "--pool-dir", str(pool),
                        "--pool", "4", "--styles", "4", "--steps", "10", "--space", "w", "--bandwidth", "0.3"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    dst = tmp_path / "centres.safetensors"
    r = subprocess.run([perm_cli, "model", "fit-beta-centres", str(kernel), str(dst), "--pool-dir", str(pool),
                        "--pool", "4", "--bandwidth", "0"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "4 beta centres" in r.stdout, r.stdout
    k, m = perm.Model.load(str(kernel)), perm.Model.load(str(dst))
    assert k.beta_centres() is None
    centres, h = m.beta_centres()
    assert centres.shape == (4, np.asarray(m.sample_beta(0)).shape[1]) and h == 0.0, (centres.shape, h)
    rec = json.loads(m.metadata["training"])["beta_centres"]
    assert rec["candidates"] == 4 and 1 <= rec["distinct_styles"] <= 4 and rec["bandwidth"] == 0, rec
    # Each centre's β is one of the training styles' β through the encoder.
    styles = []
    for t in sorted(pool.glob("texture_*.safetensors")):
        coeffs, mask, _ = perm.io.read_texture(str(t))
        styles.append(np.asarray(m.encode_beta(coeffs[10:], mask.astype(np.float32)))[0])
    assert len(styles) == 4
    for c in centres:
        assert min(np.abs(c - s).max() for s in styles) < 1e-4 * (1 + np.abs(c).max())
    # At bandwidth 0 the β drawn for a haircut is its centre's own β; without a θ, the β prior alone draws.
    theta = m.sample_theta(2)
    beta = np.asarray(m.sample_beta(7, theta))
    assert min(np.abs(beta[0] - c).max() for c in centres) == 0.0
    np.testing.assert_array_equal(m.sample_beta(7), k.sample_beta(7))
    info = subprocess.run([perm_cli, "model", "info", str(dst)], capture_output=True, text=True)
    assert "beta centres: one beta per theta prior centre" in info.stdout, info.stdout
    # Python: a refused set changes nothing; None removes them; a new θ prior removes them.
    with pytest.raises(ValueError, match="one w per theta prior centre"):
        m.set_beta_centres(centres[:3], 0.5)
    with pytest.raises(ValueError, match="bandwidth"):
        m.set_beta_centres(centres, -1.0)
    assert m.beta_centres()[1] == 0.0
    m.set_beta_centres(centres, 0.25)
    assert m.beta_centres()[1] == 0.25
    m.set_beta_centres(None)
    assert m.beta_centres() is None
    refit = tmp_path / "refit.safetensors"
    r = subprocess.run([perm_cli, "model", "fit-theta-prior", str(dst), str(refit), "--pool-dir", str(pool),
                        "--pool", "4", "--styles", "4", "--steps", "5", "--space", "w", "--bandwidth", "0.3"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and "beta centres belonged to the old theta prior" in r.stdout, r.stdout + r.stderr
    assert perm.Model.load(str(refit)).beta_centres() is None
    assert "beta_centres" not in json.loads(perm.Model.load(str(refit)).metadata["training"])
    r = subprocess.run([perm_cli, "model", "fit-beta-centres", str(dst), str(tmp_path / "none.safetensors"),
                        "--remove"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and perm.Model.load(str(tmp_path / "none.safetensors")).beta_centres() is None, r.stderr


def test_train_guide_refits_or_drops_the_theta_prior(perm_cli, trained, tmp_path):
    """G changes in `perm train guide --init`, so the init model's θ prior is refitted (--theta-prior-styles N) or
    dropped (the default 0): a prior of inversions through the old G would sample the wrong haircuts."""
    out, _, _ = trained
    src = out / "perm_tiny.safetensors"
    with_prior = tmp_path / "with.safetensors"
    r = subprocess.run([perm_cli, "model", "fit-theta-prior", str(src), str(with_prior), "--pool-dir",
                        str(tmp_path / "pool"), "--pool", "3", "--styles", "3", "--steps", "5"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    base = ["train", "guide", "--init", str(with_prior), "--pool", "3", "--steps", "2", "--threads", "2"]
    r = subprocess.run([perm_cli] + base + ["--out", str(tmp_path / "refit"), "--theta-prior-styles", "3"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    m = perm.Model.load(str(tmp_path / "refit" / "perm_tiny.safetensors"))
    assert m.theta_prior() is not None
    tr = json.loads(m.metadata["training"])
    assert tr["theta_prior"]["styles"] == 3 and tr["theta_prior"]["steps"] == 150, tr["theta_prior"]
    assert tr["finetune"][-1]["trainer"] == "guide"
    assert m.theta_rejection() is None and "theta_rejection" not in tr
    # The whole sampling recipe from the trainer's options: a kernel prior in W and the rejection rule.
    r = subprocess.run([perm_cli] + base + ["--out", str(tmp_path / "recipe"), "--theta-prior-styles", "3",
                        "--theta-prior-space", "w", "--theta-prior-steps", "4", "--theta-prior-bandwidth", "0.5",
                        "--theta-prior-starts", "5",
                        "--theta-prior-penetration-weight", "100", "--theta-rejection-share", "0.3",
                        "--theta-rejection-centre-tries", "2", "--theta-rejection-shrink", "0.7"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    m = perm.Model.load(str(tmp_path / "recipe" / "perm_tiny.safetensors"))
    centres, h = m.theta_prior_centres()
    assert centres.shape == (3, m.w_dim) and h == pytest.approx(0.5)
    assert m.theta_rejection() == {"max_share": pytest.approx(0.3), "margin": pytest.approx(0.002), "max_tries": 32,
                                   "centre_tries": 2, "shrink": pytest.approx(0.7)}
    tr = json.loads(m.metadata["training"])
    assert tr["theta_prior"]["space"] == "w" and tr["theta_prior"]["steps"] == 4, tr["theta_prior"]
    assert tr["theta_prior"]["starts"] == 5, tr["theta_prior"]
    assert tr["theta_prior"]["penetration_weight"] == pytest.approx(100)
    assert tr["theta_rejection"]["centre_tries"] == 2, tr
    # Bad recipes are refused before any training.
    for extra, msg in [(["--theta-prior-space", "q"], "--theta-prior-space must be w+, w or z"),
                       (["--theta-prior-styles", "1"], "needs >= 2 styles"),
                       (["--theta-prior-styles", "3", "--theta-prior-starts", "0"], "starts must be in [1, 4096]"),
                       (["--theta-rejection-share", "1.5"], "max_share must be in [0, 1)"),
                       (["--theta-rejection-share", "0.1", "--theta-rejection-centre-tries", "40"], "centre_tries")]:
        bad = tmp_path / ("bad" + str(len(msg)))
        r = subprocess.run([perm_cli] + base + ["--out", str(bad)] + extra, capture_output=True, text=True,
                           timeout=60)
        assert r.returncode != 0 and msg in r.stderr, (extra, r.stderr)
        assert not (bad / "perm_tiny.safetensors").exists()
    r = subprocess.run([perm_cli] + base + ["--out", str(tmp_path / "drop")], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    m = perm.Model.load(str(tmp_path / "drop" / "perm_tiny.safetensors"))
    assert m.theta_prior() is None and "theta_prior" not in json.loads(m.metadata["training"])


def test_train_vae_from_a_model_keeps_its_record_and_refits_the_prior(perm_cli, trained, tmp_path):
    out, _, _ = trained
    src = out / "perm_tiny.safetensors"
    run = tmp_path / "ft"
    r = subprocess.run([perm_cli, "train", "vae", "--init", str(src), "--out", str(run), "--pool", "1", "--steps", "3",
                        "--threads", "2", "--spectral-weight", "100", "--beta-prior-components", "1"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    a, b = perm.Model.load(str(src)), perm.Model.load(str(run / "perm_tiny.safetensors"))
    ta, tb = json.loads(a.metadata["training"]), json.loads(b.metadata["training"])
    assert tb["steps"] == ta["steps"] and tb["guide"] == ta["guide"], tb
    ft = tb["finetune"]
    assert len(ft) == 1 and ft[0]["trainer"] == "vae" and ft[0]["steps"] == 3 and ft[0]["init"] == src.name, ft
    assert ft[0]["spectral_weight"] == 100 and ft[0]["l1_weight"] == 10, ft
    assert "fine-tuned by perm train vae" in b.metadata["source"], b.metadata["source"]
    # The prior was refitted to the new encoder (one pool style: its own posterior), not copied.
    assert tb["beta_prior"]["styles"] == 1
    assert not np.array_equal(a.beta_prior()[0], b.beta_prior()[0])
    # G and F are the init model's.
    theta = a.sample_theta(1)
    roots, _, _ = perm.default_head().sample_roots(30, seed=4)
    ga = np.asarray(a.generate(theta, a.beta_prior()[0], roots, filter=False).guide_strands.points)
    gb = np.asarray(b.generate(theta, a.beta_prior()[0], roots, filter=False).guide_strands.points)
    assert np.array_equal(ga, gb)
    r = subprocess.run([perm_cli, "train", "vae", "--init", str(src), "--out", str(tmp_path / "bad"), "--pool", "1",
                        "--steps", "3", "--beta-prior-components", "0"], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "--beta-prior-components must be in [1, 256]" in r.stderr, r.stderr


def test_probe_vae_script_assembles_the_init_model_with_one_vae_checkpoint(perm_cli, trained, tmp_path):
    out, _, _ = trained
    src = out / "perm_tiny.safetensors"
    before = src.stat().st_mtime_ns
    env = dict(os.environ, PERM_CLI=perm_cli, PERM_PROBE_HELD_OUT="4", PERM_PROBE_SAMPLES="4")
    probe = tmp_path / "pv"
    r = subprocess.run(["bash", str(SCRIPTS / "probe_vae.sh"), str(out), str(STEPS), str(src), str(probe)],
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"VAE {STEPS} steps on perm_tiny.safetensors's G and F" in r.stdout, r.stdout
    report = json.loads((probe / "eval.json").read_text())
    assert report["config"] == "tiny" and report["held_out_styles"] == 4
    m = perm.Model.load(str(probe / "perm_tiny.safetensors"))
    tr = json.loads(m.metadata["training"])
    assert tr["finetune"][0]["steps"] == STEPS and tr["beta_prior"]["mixture_components"] == 1, tr
    text = (probe / "descriptors.txt").read_text()
    assert text.count("curl-ratio band") == 1 and text.count("held-out styles covered, by curl ratio") == 1, text
    assert src.stat().st_mtime_ns == before  # the run is left as it was
    r = subprocess.run(["bash", str(SCRIPTS / "probe_vae.sh"), str(out), "7", str(src), str(tmp_path / "p7")],
                       env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "no vae_00000007.safetensors" in r.stderr, r.stderr


def test_beta_rejection_from_the_cli_and_python(perm_cli, trained, tmp_path):
    out, _, _ = trained
    src = out / "perm_tiny.safetensors"
    m = perm.Model.load(str(src))
    rej = tmp_path / "beta_rejecting.safetensors"
    r = subprocess.run([perm_cli, "model", "set-beta-rejection", str(src), str(rej), "--max-share", "0.2",
                        "--max-tries", "4", "--min-length", "0.02", "--probe", "6"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "of first draws pass" in r.stdout, r.stdout
    b = perm.Model.load(str(rej))
    assert b.beta_rejection() == {"max_share": pytest.approx(0.2), "margin": pytest.approx(0.002),
                                  "min_length": pytest.approx(0.02), "max_tries": 4, "max_curvature": 0.0,
                                  "kink_min_reach": 0.0}
    rec = json.loads(b.metadata["training"])["beta_rejection"]
    assert 0 <= rec["first_draw_pass_rate"] <= 1 and 1 <= rec["mean_draws"] <= 4, rec
    assert rec["mean_share_after"] <= rec["mean_share_first"] + 1e-12, rec
    for seed in range(6):
        theta = b.sample_theta(seed)
        first = b.sample_beta(seed)  # without θ: the seed's draw alone, never redrawn
        np.testing.assert_array_equal(first, m.sample_beta(seed))
        beta = b.sample_beta(seed, theta)
        draws = b.last_beta_draws()
        share = b.hair_artefact_share(theta, beta, min_length=0.02)
        assert 1 <= draws <= 4
        assert share <= 0.2 + 1e-6 or draws == 4, (seed, share, draws)
        if b.hair_artefact_share(theta, first, min_length=0.02) <= 0.2:
            assert draws == 1 and np.array_equal(beta, first)
        t2, b2 = b.sample(seed)
        np.testing.assert_array_equal(t2, theta)
        np.testing.assert_array_equal(b2, beta)  # sample() draws β for its own θ
    info = subprocess.run([perm_cli, "model", "info", str(rej)], capture_output=True, text=True)
    assert "beta rejection: random beta are redrawn for their theta" in info.stdout, info.stdout
    assert "kinked" not in info.stdout, info.stdout
    # --max-curvature: kinked strands count too (more spoilt than without), stored and printed.
    kink = tmp_path / "beta_kink.safetensors"
    r = subprocess.run([perm_cli, "model", "set-beta-rejection", str(src), str(kink), "--max-share", "0.2",
                        "--max-tries", "4", "--max-curvature", "150", "--kink-min-reach", "0.02", "--probe", "0"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "kinked (mean curvature above 150 1/m, reaching 2.0 cm or more)" in r.stdout, \
        r.stdout + r.stderr
    k = perm.Model.load(str(kink))
    assert k.beta_rejection()["max_curvature"] == pytest.approx(150.0)
    assert k.beta_rejection()["kink_min_reach"] == pytest.approx(0.02)
    assert json.loads(k.metadata["training"])["beta_rejection"]["max_curvature_per_m"] == pytest.approx(150.0)
    info = subprocess.run([perm_cli, "model", "info", str(kink)], capture_output=True, text=True)
    assert "kinked (mean curvature above 150 1/m, reaching 2.0 cm or more)" in info.stdout, info.stdout
    theta, beta = k.sample_theta(2), k.sample_beta(2)
    plain = k.hair_artefact_share(theta, beta, margin=0.05, min_length=0.0)
    assert plain < 1.0  # some strands are neither inside the head nor flung out ...
    assert k.hair_artefact_share(theta, beta, margin=0.05, min_length=0.0, max_curvature=1e-3) == 1.0  # ... all bend
    assert k.hair_artefact_share(theta, beta, margin=0.05, min_length=0.0, max_curvature=1e5) == plain
    assert k.hair_artefact_share(theta, beta, margin=0.05, min_length=0.0, max_curvature=1e-3,
                                 kink_min_reach=0.5) == plain  # no strand reaches 50 cm
    gone = tmp_path / "beta_gone.safetensors"
    r = subprocess.run([perm_cli, "model", "set-beta-rejection", str(rej), str(gone), "--remove"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert perm.Model.load(str(gone)).beta_rejection() is None
    assert "beta_rejection" not in json.loads(perm.Model.load(str(gone)).metadata["training"])
    with pytest.raises(ValueError, match="min_length must be in"):
        b.set_beta_rejection(0.1, min_length=1.0)
    assert b.beta_rejection()["max_tries"] == 4  # a refused rule changes nothing
    b.set_beta_rejection(None)
    assert b.beta_rejection() is None
    assert_refused(perm_cli, "set-beta-rejection", src, rej, [
        ([], "exists"),
        (["--max-share", "1.5", "--force"], "max_share must be in [0, 1)"),
        (["--max-tries", "0", "--force"], "max_tries must be in [1, 1000]"),
        (["--margin", "0.5", "--force"], "margin must be in [0, 0.05]"),
        (["--min-length", "-0.1", "--force"], "min_length must be in [0, 0.5]"),
        (["--probe", "-1", "--force"], "--probe must be in"),
        (["--max-curvature", "-5", "--force"], "max_curvature must be in [0, 1e5]"),
        (["--kink-min-reach", "0.7", "--force"], "kink_min_reach must be in [0, 0.5]"),
    ])


def test_kernel_theta_prior_and_theta_rejection_from_the_cli(perm_cli, trained, tmp_path):
    out, _, _ = trained
    src = out / "perm_tiny.safetensors"
    pool = tmp_path / "pool"
    kern = tmp_path / "kernel.safetensors"
    r = subprocess.run([perm_cli, "model", "fit-theta-prior", str(src), str(kern), "--pool-dir", str(pool),
                        "--pool", "4", "--styles", "4", "--steps", "10", "--space", "w", "--bandwidth", "0.5"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    m = perm.Model.load(str(kern))
    mean, axes = m.theta_prior()
    centres, h = m.theta_prior_centres()
    assert centres.shape == (4, m.w_dim) and h == pytest.approx(0.5)
    np.testing.assert_allclose(centres.mean(0), mean, atol=1e-4)  # the inverted styles, whose mean is the Gaussian's
    assert json.loads(m.metadata["training"])["theta_prior"]["kernel_bandwidth"] == pytest.approx(0.5)
    # θ = centre_c + ψ·h·z[:k] @ axes: one centre plus a vector in the axes' span, which ψ shrinks around that
    # centre (not around the mean): ψ 0 is the centre itself, and t5 = (t1 + c) / 2.
    basis = axes.T
    for seed in range(4):
        t1 = np.asarray(m.sample_theta(seed))[0]
        t5 = np.asarray(m.sample_theta(seed, truncation=0.5))[0]
        c = np.asarray(m.sample_theta(seed, truncation=0.0))[0]
        assert min(np.abs(c - k).max() for k in centres) < 1e-6, "ψ 0 is not one of the centres"
        assert np.abs(basis @ np.linalg.lstsq(basis, t1 - c, rcond=None)[0] - (t1 - c)).max() < 1e-4 * (1 + np.abs(t1).max())
        np.testing.assert_allclose(t5 - c, 0.5 * (t1 - c), atol=1e-4)
        assert np.abs(t5 - mean - 0.5 * (t1 - mean)).max() > 1e-3  # not the old pull toward the mean
    info = subprocess.run([perm_cli, "model", "info", str(kern)], capture_output=True, text=True)
    assert "theta prior: 4 kernels in W" in info.stdout, info.stdout

    # The rejection rule: recorded with its probe; a kept draw passes or used every try; a first draw that
    # passes is unchanged.
    rej = tmp_path / "rejecting.safetensors"
    r = subprocess.run([perm_cli, "model", "set-theta-rejection", str(kern), str(rej), "--max-share", "0.3",
                        "--max-tries", "5", "--centre-tries", "3", "--shrink", "0.5", "--probe", "8"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "of first draws pass" in r.stdout, r.stdout
    b = perm.Model.load(str(rej))
    assert b.theta_rejection() == {"max_share": pytest.approx(0.3), "margin": pytest.approx(0.002), "max_tries": 5,
                                   "centre_tries": 3, "shrink": pytest.approx(0.5)}
    rec = json.loads(b.metadata["training"])["theta_rejection"]
    assert 0 <= rec["first_draw_pass_rate"] <= 1 and 1 <= rec["mean_draws"] <= 5, rec
    assert rec["centre_tries"] == 3 and rec["shrink"] == pytest.approx(0.5), rec
    np.testing.assert_array_equal(b.theta_prior_centres()[0], centres)  # nothing else changed
    for seed in range(8):
        first = m.sample_theta(seed)
        t = b.sample_theta(seed)
        draws = b.last_theta_draws()
        share = b.guide_penetration_share(t)
        assert 1 <= draws <= 5
        assert share <= 0.3 + 1e-6 or draws == 5, (seed, share, draws)
        if m.guide_penetration_share(first) <= 0.3:
            assert draws == 1 and np.array_equal(t, first)
    info = subprocess.run([perm_cli, "model", "info", str(rej)], capture_output=True, text=True)
    assert "theta rejection: random theta are redrawn" in info.stdout, info.stdout
    assert "3 around one kernel centre, its bandwidth x 0.50" in info.stdout, info.stdout
    gone = tmp_path / "gone.safetensors"
    r = subprocess.run([perm_cli, "model", "set-theta-rejection", str(rej), str(gone), "--remove"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert perm.Model.load(str(gone)).theta_rejection() is None
    assert "theta_rejection" not in json.loads(perm.Model.load(str(gone)).metadata["training"])
    with pytest.raises(ValueError, match="max_share must be in"):
        b.set_theta_rejection(1.5)
    assert b.theta_rejection()["max_tries"] == 5  # a refused rule changes nothing
    assert_refused(perm_cli, "set-theta-rejection", kern, rej, [
        ([], "exists"),
        (["--max-share", "1.5", "--force"], "max_share must be in [0, 1)"),
        (["--max-tries", "0", "--force"], "max_tries must be in [1, 1000]"),
        (["--margin", "0.5", "--force"], "margin must be in [0, 0.05]"),
        (["--max-tries", "4", "--centre-tries", "5", "--force"], "centre_tries must be in [1, max_tries = 4]"),
        (["--shrink", "0", "--force"], "shrink must be in (0, 1]"),
        (["--probe", "-1", "--force"], "--probe must be in"),
    ])
    assert_refused(perm_cli, "fit-theta-prior", src, kern, [
        (["--pool-dir", str(pool), "--bandwidth", "-1", "--force"], "--bandwidth must be"),
    ])
