"""The image fit's start at the kernel θ prior's centre (fit_image(init_theta_from_prior=True)): on the shipped
model the centre chosen by its render starts much nearer a sample's own mask than θ_avg does (the no-op without
kernel centres is in test_model.py)."""
import pathlib

import numpy as np

import perm

SHIPPED = pathlib.Path(__file__).resolve().parents[3] / "assets" / "models" / "perm_compact.safetensors"


def _camera(size=96):
    return perm.Camera.look_at([0.25, -0.75, 0.05], [0, 0, -0.03], [0, 0, 1], 32.0, size, size)


def _mask_of(model, theta, beta, roots, camera):
    hair = model.generate(theta, beta, roots).strands
    return (np.asarray(perm.fit.rasterize(hair, camera)["alpha"]) > 0.5).astype(np.uint8) * 255


def test_the_prior_start_matches_a_samples_mask_better_than_theta_avg():
    model = perm.Model.load(str(SHIPPED))
    roots = np.ascontiguousarray(perm.default_head().sample_roots(1500, 0)[0], np.float32)
    cam = _camera()
    worst = []
    for seed in (2, 3):
        theta, beta = model.sample(seed, 0.7)
        mask = _mask_of(model, theta, beta, roots, cam)
        avg = model.fit_image(roots, cam, mask=mask, warmup_steps=0, steps=0)
        near = model.fit_image(roots, cam, mask=mask, warmup_steps=0, steps=0, init_theta_from_prior=True)
        assert near["initial"]["total"] <= avg["initial"]["total"]
        worst.append((seed, avg["initial"]["iou"], near["initial"]["iou"]))
        if near["initial"]["iou"] > avg["initial"]["iou"] + 0.1:
            assert not np.array_equal(near["theta"], avg["theta"])
            # the chosen start is one of the prior's centres, as W+ (every ws the centre's w)
            centres, _ = model.theta_prior_centres()
            t = np.asarray(near["theta"])
            assert np.abs(np.asarray(centres)[:, None, :] - t[None]).max(axis=(1, 2)).min() == 0.0
    assert any(n > a + 0.1 for _, a, n in worst), f"IoU at the start (seed, theta_avg, prior centre): {worst}"



def test_a_cancel_during_the_image_fits_prior_probe_stops_it():
    model = perm.Model.load(str(SHIPPED))
    roots = np.ascontiguousarray(perm.default_head().sample_roots(300, 0)[0], np.float32)
    cam = _camera(64)
    theta, beta = model.sample(2, 0.7)
    mask = _mask_of(model, theta, beta, roots, cam)
    calls = []
    r = model.fit_image(roots, cam, mask=mask, warmup_steps=3, steps=3, init_theta_from_prior=True,
                        progress=lambda step, total, terms: calls.append((step, total)) or False)
    assert r["cancelled"] and r["best_step"] == 0 and not r["history"]
    assert calls == [(0, 6)], calls
