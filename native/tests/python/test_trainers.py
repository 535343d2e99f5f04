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
    ]
    for cmd, msg in cases:
        t0 = time.time()
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        assert r.returncode != 0, cmd
        assert msg in r.stderr, f"{cmd}: {r.stderr}"
        assert time.time() - t0 < 10, f"{cmd}: took {time.time() - t0:.1f} s to fail"


def test_python_train_all_returns_losses_and_refuses_bad_inputs(tmp_path):
    with pytest.raises(ValueError, match="must be >= 1"):
        perm.train_all("tiny", str(tmp_path / "bad"), steps_vae=0)
    r = perm.train_all("tiny", str(tmp_path / "ok"), steps_guide=4, steps_superres=4, steps_vae=4, pool=1)
    assert [t["trainer"] for t in r["results"]] == ["superres", "vae", "guide"]
    for t in r["results"]:
        assert t["losses"].shape == (4, len(t["loss_names"])) and np.isfinite(t["losses"]).all()
    assert perm.Model.load(r["model_path"]).name == "tiny"
