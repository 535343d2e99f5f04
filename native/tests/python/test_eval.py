"""`perm eval MODEL` on a random tiny model: every section is printed, the JSON is valid and holds every
target, the beta swap keeps the guide strands, bad inputs fail fast naming the problem; perm.train.eval_model."""
import json
import subprocess
import time

import numpy as np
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
    assert j["theta_sampling"] == "the mapping network (as published)"
    assert all(s["theta_draws"] == s["samples"] for s in j["samples"])  # no rejection: one draw each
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
    d = perm.train.eval_model(str(tiny_model), held_out=4, samples=4, roots=100, codec_strands=50, psis=[1.0],
                        timing_roots=200, timing_runs=1)
    assert "6. full M" in d["report"]
    assert d["disentanglement"]["guide_distance_m"] == 0.0
    assert len(d["samples"]) == 1
    with pytest.raises(ValueError, match="--held-out"):
        perm.train.eval_model(str(tiny_model), held_out=0)


def _eval_descriptors_module():
    import importlib.util
    from pathlib import Path
    path = Path(__file__).resolve().parents[2] / "scripts" / "eval_descriptors.py"
    spec = importlib.util.spec_from_file_location("eval_descriptors", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_json_keeps_per_style_descriptors_and_the_script_recomputes_the_report(cli_run):
    """held_out / samples carry one descriptor row per style; native/scripts/eval_descriptors.py, which
    standardises and applies the k-NN rule in numpy, gets the report's precision and recall back."""
    r, out = cli_run
    assert r.returncode == 0, r.stderr
    j = json.loads(out.read_text())
    names = j["held_out"]["descriptors"]["names"]
    assert "curl_ratio" in names and "volume_extent" in names
    assert len(j["held_out"]["descriptors"]["rows"]) == 4
    for s in j["samples"]:
        assert len(s["descriptors"]["rows"]) == 4 and all(len(row) == len(names) for row in s["descriptors"]["rows"])
    res = _eval_descriptors_module().analyse(j, k=3)
    for q, s in zip(res["psi"], j["samples"]):
        assert q["precision"] == pytest.approx(s["precision"]) and q["recall"] == pytest.approx(s["recall"])
        assert set(q["without"]) == set(names)
        assert len(q["covered"]) == 4 and np.mean(q["covered"]) == pytest.approx(s["recall"])
    # The mean root-to-tip distance is reported beside the arc length (not scored: names has 8 entries).
    for mean in [j["held_out"]["descriptor_mean"]] + [s["descriptor_mean"] for s in j["samples"]]:
        assert 0 < mean["chord_mean"] <= mean["length_mean"] + 1e-9, mean
    assert "chord_mean" not in names and "root to tip" in r.stdout
    # Section 3's curls-kept figures are in the JSON too.
    vc = j["vae_curls"]
    assert vc["styles"] == 4 and 0 <= vc["curly"] <= 4 and vc["curl_ratio_gt"] >= 0


def test_eval_descriptors_script_refuses_a_report_without_rows(tmp_path):
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"held_out": {"descriptor_mean": {}}, "samples": []}))
    mod = _eval_descriptors_module()
    assert mod.main([str(old)]) == 1
    with pytest.raises(ValueError, match="per-style descriptors"):
        mod.analyse(json.loads(old.read_text()))


def test_precision_recall_over_sets_of_samples(perm_cli, tiny_model, tmp_path):
    """--pr-set splits the samples into consecutive sets scored separately: the report gives each set's
    precision / recall (recomputed here in numpy from the rows), their mean and their sd."""
    small = [a for a in SMALL]
    i = small.index("--samples")
    small[i + 1] = "12"
    out = tmp_path / "sets.json"
    r = subprocess.run([perm_cli, "eval", str(tiny_model), *small, "--pr-set", "4", "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "mean of 3 sets of 4 samples" in r.stdout, r.stdout
    j = json.loads(out.read_text())
    mod = _eval_descriptors_module()
    held = np.asarray(j["held_out"]["descriptors"]["rows"], float)
    mean, sd = held.mean(0), held.std(0)
    sd[~(sd > 0)] = 1.0
    for s in j["samples"]:
        assert s["pr_set"] == 4 and len(s["pr_sets"]) == 3
        rows = (np.asarray(s["descriptors"]["rows"], float) - mean) / sd
        for n, (p, rc) in enumerate(s["pr_sets"]):
            want = mod.precision_recall((held - mean) / sd, rows[4 * n:4 * n + 4], 3)
            assert (p, rc) == pytest.approx(want), (n, (p, rc), want)
        ps, rs = np.array(s["pr_sets"]).T
        assert s["precision"] == pytest.approx(ps.mean()) and s["recall"] == pytest.approx(rs.mean())
        assert s["recall_sd"] == pytest.approx(rs.std(ddof=1)) and s["precision_sd"] == pytest.approx(ps.std(ddof=1))
    res = mod.analyse(j, k=3)
    for q, s in zip(res["psi"], j["samples"]):
        assert q["precision"] == pytest.approx(s["precision"]) and q["recall"] == pytest.approx(s["recall"])
    r = subprocess.run([perm_cli, "eval", str(tiny_model), *SMALL, "--pr-set", "2"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode != 0 and "--pr-set" in r.stderr, r.stderr


def test_eval_descriptors_curvature_by_curl_band(cli_run):
    """The curl-ratio bands cover every style once; each band's mean curvature and length are its rows'."""
    r, out = cli_run
    assert r.returncode == 0, r.stderr
    j = json.loads(out.read_text())
    names = j["held_out"]["descriptors"]["names"]
    ci, vi = names.index("curl_ratio"), names.index("curvature_mean")
    bands = _eval_descriptors_module().curl_bands(j)
    held = np.asarray(j["held_out"]["descriptors"]["rows"], float)
    assert sum(b["held_out"][0] for b in bands) == len(held)
    for b in bands:
        lo, hi = b["band"]
        sel = (held[:, ci] >= lo) & (held[:, ci] < hi)
        if sel.any():
            assert b["held_out"][1] == pytest.approx(held[sel, vi].mean())
        li = names.index("length_mean")
        if sel.any():
            assert b["held_out"][2] == pytest.approx(held[sel, li].mean())
        for (psi, count, _, _), s in zip(b["psi"], j["samples"]):
            rows = np.asarray(s["descriptors"]["rows"], float)
            assert psi == s["psi"] and count == int(((rows[:, ci] >= lo) & (rows[:, ci] < hi)).sum())
    for s in j["samples"]:
        assert sum(b["psi"][j["samples"].index(s)][1] for b in bands) == len(s["descriptors"]["rows"])


def test_eval_reports_the_theta_rejection_and_its_draws(perm_cli, tiny_model, tmp_path):
    m = perm.Model.load(str(tiny_model))
    m.set_theta_rejection(0.0, max_tries=3)  # every draw with a guide inside the head is redrawn
    path = tmp_path / "rejecting.safetensors"
    m.save(str(path))
    draws = []
    for seed in range(4):
        m.sample_theta(seed)
        draws.append(m.last_theta_draws())
    out = tmp_path / "eval.json"
    r = subprocess.run([perm_cli, "eval", str(path), *SMALL, "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "theta draws per sample (rejection)" in r.stdout, r.stdout
    j = json.loads(out.read_text())
    assert "redrawn while > 0.0 % of hair guides are 2.0 mm inside the head (at most 3 draws)" in j["theta_sampling"]
    s = j["samples"][0]
    assert s["samples"] <= s["theta_draws"] <= 3 * s["samples"]
    # The eval's samples are the model's: seeds 0.. at psi 1, so the same draws as sample_theta made here.
    assert s["theta_draws"] == sum(draws)


def test_eval_draws_beta_for_each_samples_theta_under_a_beta_rejection(perm_cli, tiny_model, tmp_path):
    m = perm.Model.load(str(tiny_model))
    m.set_beta_rejection(0.0, max_tries=3)  # every draw with a spoilt strand is redrawn
    path = tmp_path / "beta_rejecting.safetensors"
    m.save(str(path))
    draws = []
    for seed in range(4):
        m.sample_beta(seed, m.sample_theta(seed))
        draws.append(m.last_beta_draws())
    out = tmp_path / "eval.json"
    r = subprocess.run([perm_cli, "eval", str(path), *SMALL, "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "beta draws per sample (rejection)" in r.stdout, r.stdout
    j = json.loads(out.read_text())
    assert "redrawn while > 0.0 % of the hair at the guide roots" in j["beta_sampling"], j["beta_sampling"]
    s = j["samples"][0]
    assert s["samples"] <= s["beta_draws"] <= 3 * s["samples"]
    # The eval's samples are the model's: seeds 0.. at psi 1, each β drawn for its own θ.
    assert s["beta_draws"] == sum(draws)
    assert len(s["sample_artefact_rates"]) == s["samples"]
