"""`perm eval MODEL` on a random tiny model: every section is printed, the JSON is valid and holds every
target, the beta swap keeps the guide strands, bad inputs fail fast naming the problem; perm.eval_model."""
import json
import subprocess
import time

import pytest

import perm

SMALL = ["--held-out", "4", "--samples", "4", "--roots", "150", "--codec-strands", "100",
         "--timing-roots", "500", "--timing-runs", "2"]
SECTIONS = ["1. codec", "2. F upsampling", "3. VAE reconstruction", "4. sample quality", "5. disentanglement",
            "6. full M"]


@pytest.fixture(scope="module")
def tiny_model(perm_cli, assets_dir, tmp_path_factory):
    path = tmp_path_factory.mktemp("eval") / "tiny.safetensors"
    r = subprocess.run([perm_cli, "model", "random", "--config", "tiny", "--seed", "2", "--codec",
                        str(assets_dir / "models" / "codec.safetensors"), "--out", str(path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return path


@pytest.fixture(scope="module")
def cli_run(perm_cli, tiny_model, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval_json") / "eval.json"
    r = subprocess.run([perm_cli, "eval", str(tiny_model), *SMALL, "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    return r, out


def test_cli_prints_every_section_and_exits_0(cli_run):
    r, _ = cli_run
    assert r.returncode == 0, f"perm eval failed:\n{r.stdout}\n{r.stderr}"
    for s in SECTIONS:
        assert s in r.stdout, f"section '{s}' missing from:\n{r.stdout}"
    # Every target is judged (a random model misses most: still exit 0, it is a report).
    assert "PASS" in r.stdout or "MISS" in r.stdout
    assert "targets met" in r.stdout


def test_cli_writes_valid_json_with_every_target(cli_run):
    r, out = cli_run
    assert r.returncode == 0, r.stderr
    j = json.loads(out.read_text())
    assert j["held_out_styles"] == 4
    assert [e["coeffs"] for e in j["codec"]["errors"]] == [10, 64]
    assert j["codec"]["errors"][1]["position_error_m"] < j["codec"]["errors"][0]["position_error_m"]
    assert [s["psi"] for s in j["samples"]] == pytest.approx([1.0, 0.7])
    for s in j["samples"]:
        assert 0.0 <= s["precision"] <= 1.0 and 0.0 <= s["recall"] <= 1.0
        assert s["roots"] == 4 * 150
    assert j["disentanglement"]["pairs"] == 2
    assert j["disentanglement"]["guide_distance_m"] == 0.0, "beta must not move the guide strands"
    t = j["targets"]
    for name in ["codec64_position_mm", "superres_position_mm", "vae_position_mm", "precision_psi_1.00",
                 "recall_psi_0.70", "artefact_rate_psi_1.00", "guide_distance_m", "full_m_ms"]:
        assert name in t and isinstance(t[name]["pass"], bool), name
    assert t["guide_distance_m"]["pass"] is True
    assert len(j["timing"]["runs_ms"]) == 2 and j["timing"]["median_ms"] > 0


@pytest.mark.parametrize("args, needle", [
    (["--held-out", "0"], "--held-out"),
    (["--samples", "2"], "--samples"),
    (["--roots", "0"], "--roots"),
    (["--psi", "nan"], "--psi"),
])
def test_bad_options_fail_fast(perm_cli, tiny_model, args, needle):
    t0 = time.time()
    r = subprocess.run([perm_cli, "eval", str(tiny_model), *args], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    assert needle in r.stderr, r.stderr
    assert time.time() - t0 < 5, "options must be checked before any long work"


def test_bad_files_fail_fast(perm_cli, tiny_model, tmp_path):
    missing = tmp_path / "nope.safetensors"
    r = subprocess.run([perm_cli, "eval", str(missing)], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "nope.safetensors" in r.stderr, r.stderr
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a model at all")
    r = subprocess.run([perm_cli, "eval", str(junk)], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "junk.safetensors" in r.stderr, r.stderr
    t0 = time.time()
    r = subprocess.run([perm_cli, "eval", str(tiny_model), "--json", str(tmp_path / "no" / "dir" / "e.json")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "--json" in r.stderr, r.stderr
    assert time.time() - t0 < 5


def test_python_eval_model(tiny_model):
    d = perm.eval_model(str(tiny_model), held_out=4, samples=4, roots=100, codec_strands=50, psis=[1.0],
                        timing_roots=200, timing_runs=1)
    assert "6. full M" in d["report"]
    assert d["disentanglement"]["guide_distance_m"] == 0.0
    assert len(d["samples"]) == 1
    with pytest.raises(ValueError, match="--held-out"):
        perm.eval_model(str(tiny_model), held_out=0)
