"""Training data side through Python and the CLI: seeds, pairs, mirror, texture fit, codec trainer,
checkpoints, bad inputs. Small styles and few strands (the whole file runs in seconds)."""
import json
import subprocess

import numpy as np
import pytest

import perm


@pytest.fixture(scope="module")
def head(assets_dir):
    return perm.Head.load(str(assets_dir / "head"))


@pytest.fixture(scope="module")
def codec(head):
    return perm.train.train_codec(head, styles=4, strands_per_style=400)


@pytest.fixture(scope="module")
def groom(head):
    env = perm.groom.GroomEnvironment(head)
    positions, normals = head.sample_roots(800, 5)[:2]
    strands, has_hair = env.grow(perm.groom.sample_style(perm.groom.held_out_seed(2)), positions, normals)
    keep = np.flatnonzero(np.asarray(has_hair))
    return perm.Strands.from_array(strands.as_array()[keep])


def test_held_out_seeds_never_meet_training_seeds():
    base = perm.groom.HELD_OUT_SEED_BASE
    for i in (0, 1, 1000, base - 1):
        assert not perm.groom.is_held_out_seed(perm.groom.training_seed(i))
        assert perm.groom.is_held_out_seed(perm.groom.held_out_seed(i))
    with pytest.raises(IndexError):
        perm.groom.training_seed(base)


def test_pairs_keep_one_half_of_the_style():
    base, curls, haircut = (json.loads(s) for s in perm.groom.pair(12))
    assert base["global"] == curls["global"] and base["local"] != curls["local"]
    assert base["local"] == haircut["local"] and base["global"] != haircut["global"]


def test_mirror_twice_is_the_identity(head, codec, groom):
    m = perm.hair.mirror(groom)
    assert np.array_equal(np.asarray(m.points)[:, 0], -np.asarray(groom.points)[:, 0])
    assert perm.hair.mirror(m) == groom
    coeffs, mask = perm.groom.GroomEnvironment(head).texture(perm.groom.sample_style(3), codec, 24)
    c1, m1 = perm.train.mirror_texture(coeffs, mask, codec, head)
    assert np.array_equal(m1, mask[:, ::-1])
    c2, m2 = perm.train.mirror_texture(c1, m1, codec, head)
    assert np.array_equal(m2, mask)
    assert np.abs(c2 - coeffs).max() < 1e-4 * np.abs(coeffs).max()


def test_texture_fit_lowers_the_error(head, codec, groom):
    fit = perm.train.fit_texture(groom, head, codec, resolution=24, iterations=30)
    assert fit["coeffs"].shape == (64, 24, 24) and fit["mask"].shape == (24, 24)
    assert fit["roots_uvw"].shape == (len(groom), 3)
    assert fit["loss_final"] < fit["loss_initial"]
    assert fit["position_error_final"] < fit["position_error_initial"]
    # Every root's texel carries hair.
    assert fit["mask"].reshape(-1)[fit["root_texels"]].all()


def test_bad_inputs_fail_with_clear_messages(tmp_path, head, codec):
    with pytest.raises(ValueError, match="holds no hair file"):
        perm.io.list_hair_files(str(tmp_path))
    bad = tmp_path / "broken.data"
    bad.write_bytes(b"\x05\x00")
    with pytest.raises(Exception, match="broken.data"):
        perm.train.load_training_strands(str(bad))
    with pytest.raises(ValueError, match="at least 64"):
        perm.train.check_training_codec(codec.truncate(10), 64)
    with pytest.raises(Exception, match="broken.data"):
        perm.train.fit_hair_folder(str(tmp_path), str(tmp_path / "cache"), head, codec)
    assert not (tmp_path / "cache").exists()


def test_checkpoint_round_trip_and_latest(tmp_path):
    for step in (5, 50, 7):
        perm.train.write_checkpoint(perm.train.checkpoint_path(str(tmp_path), "vae", step), step,
                              {"w": np.full((2, 3), step, np.float32)}, json.dumps({"lr": 0.002}))
    latest = perm.train.latest_checkpoint(str(tmp_path), "vae")
    step, tensors, state = perm.train.read_checkpoint(latest)
    assert step == 50 and tensors["w"].shape == (2, 3) and float(tensors["w"][0, 0]) == 50.0
    assert json.loads(state) == {"lr": 0.002}
    assert perm.train.latest_checkpoint(str(tmp_path), "g") == ""


def test_contact_sheet(head, codec):
    tex = perm.groom.GroomEnvironment(head).texture(perm.groom.sample_style(1), codec, 16)
    sheet = perm.train.texture_contact_sheet([tex, tex], [0, 10], 20)
    assert sheet.shape == (2 * 20 + 3 * 2, 3 * 20 + 4 * 2, 3) and sheet.dtype == np.uint8


def test_cli_trains_evaluates_and_fits(perm_cli, tmp_path, groom):
    run = lambda *a: subprocess.run([perm_cli, *a], check=True, capture_output=True, text=True).stdout
    out = run("train", "codec", "--styles", "3", "--strands", "300", "--out", str(tmp_path / "c.safetensors"),
              "--eval-styles", "2", "--eval-strands", "200")
    assert "held-out: 2 styles" in out and "position error mm" in out
    ev = run("eval-codec", str(tmp_path / "c.safetensors"), "--styles", "2", "--strands", "200", "--coeffs", "10,64")
    rows = [l.split() for l in ev.splitlines() if l.strip() and l.split()[0] in ("10", "64")]
    assert len(rows) == 2 and float(rows[1][1]) < float(rows[0][1])  # 64 coefficients beat 10
    perm.io.write_hair(str(tmp_path / "g.ply"), groom)
    fit = run("texture", "fit", str(tmp_path / "g.ply"), "--codec", str(tmp_path / "c.safetensors"),
              "--out", str(tmp_path / "t.safetensors"), "--resolution", "32", "--iterations", "10",
              "--sheet", str(tmp_path / "t.png"))
    assert "position error" in fit and (tmp_path / "t.png").exists()
    coeffs, mask, meta = perm.io.read_texture(str(tmp_path / "t.safetensors"))
    assert coeffs.shape == (64, 32, 32) and mask.any() and meta["frame"] == "blender"
    bad = subprocess.run([perm_cli, "train", "hair-folder", str(tmp_path / "none"), "--codec",
                          str(tmp_path / "c.safetensors"), "--cache", str(tmp_path / "cache")],
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "no such directory" in bad.stderr


def test_texture_pool_and_dataset(tmp_path, head, codec):
    assert perm.train.build_texture_pool(str(tmp_path), head, codec, 0, 2, resolution=12) == 2
    assert perm.train.build_texture_pool(str(tmp_path), head, codec, 0, 2, resolution=12) == 0  # resumable
    ds = perm.train.TextureDataset(str(tmp_path), codec, head, 12)
    assert len(ds) == 2
    coeffs, mask = ds.get(0)
    mc, mm = ds.get(0, mirror=True)
    assert coeffs.shape == (64, 12, 12) and np.array_equal(mm, mask[:, ::-1])
    assert ds.batch(3, 10, 4) == ds.batch(3, 10, 4)
    with pytest.raises(ValueError, match=r"\[C, 16, 16\]"):
        perm.train.TextureDataset(str(tmp_path), codec, head, 16)
