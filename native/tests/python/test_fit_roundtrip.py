"""Image-fit round trip through Cycles (issue 7): a known groom rendered in headless Blender from a known camera
(alpha = hair mask), fitted back by `perm fit-image`; and the astronaut inputs committed for the photograph fit.

The round trip runs native/scripts/fit_tools/fit_roundtrip.py at CI size (224^2, 4 samples, 1500 strands,
60 iterations; the full-size figures come from native/scripts/fit_figures.sh). Thresholds were set below what
the fit reaches on this machine, with margin, and above what the start reaches (measured figures in
docs/FIT.md, "Cycles round trip").
"""
import json
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest

REPO = pathlib.Path(__file__).resolve().parents[3]
TOOLS = REPO / "native" / "scripts" / "fit_tools"
sys.path.insert(0, str(TOOLS))

import fit_roundtrip  # noqa: E402
from pngio import read_png, write_png  # noqa: E402

BLENDER = shutil.which("blender")


@pytest.fixture(scope="module")
def roundtrip(tmp_path_factory, perm_cli):
    if BLENDER is None:
        pytest.skip("blender not on PATH (the round trip renders its target with Cycles)")
    out = tmp_path_factory.mktemp("roundtrip")
    return fit_roundtrip.run(str(out), perm_cli, BLENDER, size=224, samples=4, strands=1500, iterations=60)


def test_roundtrip_mask_iou_improves(roundtrip):
    # Measured at this size (docs/FIT.md): 0.45 -> 0.86.
    s, f = roundtrip["start"], roundtrip["fit"]
    assert roundtrip["target_pixels"] > 1000, "the Cycles render shows hardly any hair"
    assert s["iou"] < 0.55, f"the start already matches the target ({s['iou']:.3f}): the test proves nothing"
    assert f["iou"] >= 0.75, f"fitted mask IoU {f['iou']:.3f}"
    assert f["iou"] > s["iou"] + 0.2


def test_roundtrip_orientation_improves(roundtrip):
    # Measured: 50 -> 22 degrees against the known strands, 47 -> 13 against the image's Gabor map.
    s, f = roundtrip["start"], roundtrip["fit"]
    assert s["orient_gt_deg"] > 35.0 and s["orient_img_deg"] > 35.0
    assert f["orient_gt_deg"] < 30.0 and f["orient_gt_deg"] < s["orient_gt_deg"] - 10.0
    assert f["orient_img_deg"] < 20.0


def test_roundtrip_3d_position_error(roundtrip):
    # Measured: seen hair to the nearest fitted point 13.3 -> 10.9 mm; point-to-point 66.7 -> 66.5 mm (one view
    # moves the points across the image, not in depth, and a silhouette may be covered by other strands).
    s, f = roundtrip["start"], roundtrip["fit"]
    assert np.isfinite(f["pos_mm"]) and np.isfinite(f["cover_mm"])
    assert f["cover_mm"] < s["cover_mm"] - 1.0, f"{s['cover_mm']:.1f} -> {f['cover_mm']:.1f} mm"
    assert f["pos_mm"] < s["pos_mm"] + 1.0, f"3D error grew: {s['pos_mm']:.1f} -> {f['pos_mm']:.1f} mm"


SHIPPED = REPO / "assets" / "models" / "perm_compact.safetensors"


@pytest.fixture(scope="module")
def model_roundtrip(tmp_path_factory, perm_cli):
    """The same round trip through the shipped model: target `perm generate --seed 1 --truncation 0.7` (of seeds
    1-4 the one whose silhouette the averages cover least, docs/FIT.md), reference start θ_avg, β_avg, fit
    `perm fit-image --model --init-theta-from-prior` (as the add-on fits: from the kernel θ prior's best-matching
    centre at the centre learning rate) with its default steps (40 θ-only + 150 joint). Shorter fits stop
    while the depth is still moving: at 20 + 60 steps the ninth model's point-to-point error ended anywhere from
    26.7 to 36.7 mm (start 39.0) depending only on the kernel set's rounding, at the defaults 23.5-24.5 mm."""
    if BLENDER is None:
        pytest.skip("blender not on PATH (the round trip renders its target with Cycles)")
    assert SHIPPED.is_file(), f"the shipped model {SHIPPED} is missing"
    out = tmp_path_factory.mktemp("roundtrip_model")
    return fit_roundtrip.run(str(out), perm_cli, BLENDER, size=224, samples=4, strands=2000, iterations=150,
                             model=str(SHIPPED), model_seed=1, warmup=40, fit_args=("--init-theta-from-prior",))


def test_model_roundtrip_recovers_mask_and_depth(model_roundtrip):
    # Measured, tenth model, from the prior's best centre at lr 0.02, seeds 1-4: IoU 0.157 -> 0.903, 0.305 -> 0.902,
    # 0.421 -> 0.903, 0.446 -> 0.848; point-to-point 84.7 -> 3.7, 34.8 -> 6.4, 185 -> 56.2, 72.4 -> 18.2 mm; seen hair
    # to the fit 4.5 -> 3.1, 4.7 -> 3.1, 17.0 -> 6.4, 11.4 -> 4.8 mm.
    # From θ_avg (lr 0.05), tenth model (its θ prior over 512 styles), seed 1: IoU 0.157 -> 0.896, point-to-point 84.7 -> 21.3 mm,
    # seen hair to the fit 4.5 -> 4.1 mm; seed 2: 0.305 -> 0.875, 34.8 -> 32.1 mm, 4.7 -> 6.4 mm; seed 3 (hair to
    # 74 cm, out of the frame): 0.421 -> 0.889 but 185 -> 320 mm (the fit grows strands to 2.2 m where the image
    # does not see them); seed 4: 0.446 -> 0.823, 72.4 -> 53.7 mm, 11.4 -> 7.2 mm.
    # Ninth model at these settings (truncation around the kernel's centre), seed 2: IoU 0.203 -> 0.815,
    # point-to-point 77.3 -> 22.6 mm, seen hair to the fit 6.9 -> 5.0 mm; seed 3: 0.304 -> 0.877, 49.8 -> 23.2,
    # 5.7 -> 5.4 mm; seed 1 (the target before, whose sample the rule changed): 0.419 -> 0.869, 41.6 -> 32.9 mm,
    # but its seen hair 5.9 -> 6.7 mm (the averages already cover it; the fit trades that for the silhouette).
    # Under truncation toward the mean, seed 1: IoU 0.355 -> 0.86-0.87, 39.0 -> 23.5-24.5 mm, 6.5 -> 5.1-5.6 mm
    # (AVX-512 and AVX2 kernels). Earlier (docs/FIT.md, 20 + 60 steps): fourth
    # shipped model IoU 0.232 -> 0.741, point-to-point 120.4 -> 35.3 mm; third
    # 0.231 -> 0.727, 120.3 -> 25.5 mm; second 0.539 -> 0.709, 72.6 -> 59.1 mm (the model's prior moves the
    # unseen hair too, unlike the point fit).
    s, f = model_roundtrip["start"], model_roundtrip["fit"]
    assert model_roundtrip["target_pixels"] > 1000, "the Cycles render shows hardly any hair"
    assert s["iou"] < 0.65, f"the averages already match the target ({s['iou']:.3f}): the test proves nothing"
    assert f["iou"] >= 0.62 and f["iou"] > s["iou"] + 0.08, f"mask IoU {s['iou']:.3f} -> {f['iou']:.3f}"
    assert np.isfinite(f["pos_mm"]) and f["pos_mm"] < s["pos_mm"] - 8.0 and f["pos_mm"] < 0.5 * s["pos_mm"], \
        f"3D error {s['pos_mm']:.1f} -> {f['pos_mm']:.1f} mm"
    assert f["cover_mm"] < s["cover_mm"], f"seen hair to the fit {s['cover_mm']:.1f} -> {f['cover_mm']:.1f} mm"


def test_render_script_rejects_a_bad_camera(tmp_path):
    if BLENDER is None:
        pytest.skip("blender not on PATH")
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"width": 64, "height": 64, "fov_deg": 30}))  # not the explicit form
    p = subprocess.run([BLENDER, "-b", "--factory-startup", "-noaudio", "-P", str(TOOLS / "render_fit_target.py"),
                        "--", "--hair", str(tmp_path / "none.data"), "--camera", str(cam), "--head",
                        str(REPO / "assets" / "head" / "head.obj"), "--out", str(tmp_path / "x.png")],
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=120)
    assert p.returncode != 0
    assert "cam.json" in p.stdout and '"fx"' in p.stdout
    assert not (tmp_path / "x.png").exists()


def test_orientation_error_is_symmetric_and_in_degrees():
    phi = np.array([[0.0, 0.5]])
    a = np.stack([np.cos(2 * phi), np.sin(2 * phi)], axis=2)
    b = np.stack([np.cos(2 * (phi + np.pi)), np.sin(2 * (phi + np.pi))], axis=2)  # the same lines, flipped
    assert fit_roundtrip.orientation_error_deg(a, b, np.ones((1, 2))) == pytest.approx(0.0, abs=1e-4)
    c = np.stack([np.cos(2 * (phi + 0.3)), np.sin(2 * (phi + 0.3))], axis=2)
    assert fit_roundtrip.orientation_error_deg(a, c, np.ones((1, 2))) == pytest.approx(np.degrees(0.3), rel=1e-4)


def test_astronaut_mask_is_reproduced_by_its_script(tmp_path):
    """The committed mask is what astronaut_mask.py makes from the committed photograph."""
    import astronaut_mask

    d = REPO / "assets" / "test_images"
    out = tmp_path / "mask.png"
    astronaut_mask.main(["--image", str(d / "astronaut.png"), "--out", str(out)])
    made, committed = read_png(str(out)), read_png(str(d / "astronaut_hair_mask.png"))
    assert made.shape == committed.shape == (512, 512, 1)
    assert np.array_equal(made, committed)
    frac = (committed > 127).mean()
    assert 0.02 < frac < 0.08, f"hair covers {frac:.3f} of the portrait"


def test_astronaut_camera_sees_the_head(perm_cli, tmp_path):
    """The committed camera is valid for the photograph (perm checks size and head in view before fitting)."""
    d = REPO / "assets" / "test_images"
    bad = tmp_path / "small.png"
    write_png(str(bad), np.zeros((32, 32, 3), np.uint8))
    init = tmp_path / "one.data"  # one valid strand: the failure must come from the sizes
    init.write_bytes(np.array([1, 2], np.int32).tobytes() + np.array([0, 0, 0.1, 0, 0, 0.05], np.float32).tobytes())
    p = subprocess.run([perm_cli, "fit-image", str(bad), "--mask", str(bad), "--camera", str(d / "astronaut_camera.json"),
                        "--init", str(init), "--out", str(tmp_path / "o.data")],
                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=120)
    assert p.returncode != 0 and "512x512" in p.stdout and "32x32" in p.stdout, p.stdout
    cam = json.loads((d / "astronaut_camera.json").read_text())
    assert (cam["width"], cam["height"]) == (512, 512)


def test_pngio_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    for shape in ((5, 7), (4, 3, 3), (6, 2, 4)):
        a = rng.integers(0, 256, shape, dtype=np.uint8)
        write_png(str(tmp_path / "a.png"), a)
        b = read_png(str(tmp_path / "a.png"))
        assert np.array_equal(b.reshape(a.shape), a)
    (tmp_path / "bad.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="bad.png"):
        read_png(str(tmp_path / "bad.png"))
