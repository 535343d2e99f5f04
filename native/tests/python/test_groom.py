"""The groom engine through Python: styles as JSON, growth on our head, textures, validation."""
import json

import numpy as np
import pytest

import perm


@pytest.fixture(scope="module")
def head(assets_dir):
    return perm.Head.load(str(assets_dir / "head"))


@pytest.fixture(scope="module")
def env(head):
    return perm.groom.GroomEnvironment(head)


@pytest.fixture(scope="module")
def roots(head):
    positions, normals = head.sample_roots(1500, 3)[:2]
    return np.asarray(positions, np.float32), np.asarray(normals, np.float32)


def test_prior_styles_grow_on_the_head_without_penetration(env, roots):
    for seed in range(6):
        style = perm.groom.sample_style(seed)
        strands, has_hair = env.grow(style, *roots)
        assert strands.num_strands == len(roots[0]) and strands.uniform_size == 100
        arr = strands.as_array()
        np.testing.assert_array_equal(arr[:, 0], roots[0])  # strands start at their roots
        stats = env.stats(strands, has_hair)
        assert stats["penetration_rate"] <= 0.001, (seed, json.loads(style)["family"])
        # Independent check of the same bound with the environment's distance at every non-root point.
        d = env.signed_distance(arr[has_hair == 1, 1:].reshape(-1, 3))
        assert np.mean(d < -0.001) <= 0.001


def test_large_curls_stay_out_of_the_ears_and_face(env, roots):
    # Type III curls (the largest radius) around the ears were the hardest case for the 0.1 % bound.
    worst = 0.0
    for seed in range(12):
        style = perm.groom.with_curl_type(perm.groom.sample_style(seed, "centre_part"), 3, seed)
        strands, has_hair = env.grow(style, *roots)
        worst = max(worst, env.stats(strands, has_hair)["penetration_rate"])
    assert worst <= 0.001, f"{worst * 100:.3f} % of points more than 1 mm inside"


def test_same_seed_same_strands_and_style_json_round_trips(env, roots):
    style = perm.groom.sample_style(21, "bob")
    a, _ = env.grow(style, *roots)
    b, _ = env.grow(perm.groom.validate_style(style), *roots)
    assert a == b
    assert json.loads(style)["family"] == "bob"


def test_pairs_keep_one_half_of_the_style(roots):
    style = json.loads(perm.groom.sample_style(5))
    curls = json.loads(perm.groom.with_other_curls(json.dumps(style), 99))
    cut = json.loads(perm.groom.with_other_haircut(json.dumps(style), 99))
    assert curls["global"] == style["global"] and curls["local"]["curl_type"] != style["local"]["curl_type"]
    assert cut["local"] == style["local"] and cut["family"] != style["family"]


def test_bad_styles_are_rejected_naming_the_field():
    style = json.loads(perm.groom.sample_style(1))
    style["global"]["length_top"] = -0.2
    with pytest.raises(ValueError, match="length_top"):
        perm.groom.validate_style(json.dumps(style))
    style = json.loads(perm.groom.sample_style(1))
    style["local"]["curl_type"] = 9
    with pytest.raises(ValueError, match="curl_type"):
        perm.groom.validate_style(json.dumps(style))
    with pytest.raises(ValueError, match="family"):
        perm.groom.sample_style(1, "mullet")


def test_texture_of_a_style_decodes_to_the_grown_strands(env, head, tmp_path):
    # A codec fitted on groom strands, then the style's 64-channel texture: decoding the texel at a
    # texel's own root gives back the strand grown there (up to the codec's reconstruction error).
    pos, nrm = head.sample_roots(4000, 8)[:2]
    fit_strands = [env.grow(perm.groom.sample_style(s), pos, nrm)[0] for s in range(8)]
    codec = perm.StrandCodec.fit(fit_strands, num_coeffs=64)
    style = perm.groom.sample_style(2)
    coeffs, mask = env.texture(style, codec, resolution=32)
    assert coeffs.shape == (64, 32, 32) and mask.shape == (32, 32)
    assert 0.2 < mask.mean() < 0.95
    # Recompute the roots of hair texels independently: texel centre -> spherical uv -> ray cast.
    rows, cols = np.nonzero(mask)
    uv_hat = np.stack([cols / 31.0, rows / 31.0], 1).astype(np.float32)
    uv = perm.scalp.unrescale_uv(uv_hat, head.scalp_bounds)
    texel_roots, hit = head.spherical_to_cartesian(uv)
    assert hit.all()
    grown, _ = env.grow(style, texel_roots)
    decoded = codec.decode(np.ascontiguousarray(coeffs[:, rows, cols].T), texel_roots)
    err = perm.hair.position_error(decoded, grown)
    print(f"texture vs grown: {err * 1e3:.3f} mm")
    assert err < 0.004, f"texture decodes {err * 1e3:.2f} mm away from the grown strands"
    path = tmp_path / "t.safetensors"
    perm.io.write_texture(str(path), coeffs, mask)
    c2, m2, meta = perm.io.read_texture(str(path))
    np.testing.assert_array_equal(c2, coeffs)
    np.testing.assert_array_equal(m2, mask)
    assert meta["format"] == "perm-texture"


def test_cli_dataset_writes_styles_textures_and_grooms(perm_cli, tmp_path):
    import subprocess

    run = lambda *a: subprocess.run([perm_cli, *a], capture_output=True, text=True, timeout=300)
    r = run("groom", "dataset", "--seeds", "3-4", "--strands", "800", "--out", str(tmp_path / "g"))
    assert r.returncode == 0, r.stderr
    r = run("codec", "fit", str(tmp_path / "g" / "style_3.data"), str(tmp_path / "g" / "style_4.data"),
            "--out", str(tmp_path / "codec.safetensors"))
    assert r.returncode == 0, r.stderr
    r = run("groom", "dataset", "--seeds", "5-5", "--pairs", "--codec", str(tmp_path / "codec.safetensors"),
            "--resolution", "32", "--out", str(tmp_path / "t"))
    assert r.returncode == 0, r.stderr
    names = sorted(p.name for p in (tmp_path / "t").iterdir())
    assert names == sorted(f"style_5{s}.{e}" for s in ("", "_curls", "_haircut") for e in ("json", "safetensors"))
    info = run("info", str(tmp_path / "t" / "style_5.safetensors"))
    assert info.returncode == 0 and "perm-texture" in info.stdout and "[64, 32, 32]" in info.stdout, info.stdout
    coeffs, mask, meta = perm.io.read_texture(str(tmp_path / "t" / "style_5.safetensors"))
    assert json.loads(meta["style"])["seed"] == 5
    # A bad seed range and a missing codec fail before any work, with a message.
    r = run("groom", "dataset", "--seeds", "9-3", "--out", str(tmp_path / "x"))
    assert r.returncode != 0 and "--seeds" in r.stderr
    r = run("groom", "dataset", "--seeds", "1", "--codec", str(tmp_path / "missing.safetensors"), "--out", str(tmp_path / "x"))
    assert r.returncode != 0 and "missing.safetensors" in r.stderr
