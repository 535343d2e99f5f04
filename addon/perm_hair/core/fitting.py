"""Fitting Perm parameters to a 3D groom or to an image, and condition renders (bpy-free).

The bpy layer (fit_ops.py) reads Blender data into the plain arrays these functions take:
  points [P, 3] float32 + sizes [C] int (Curves, metres, in the head's object space), camera pose
  `cam_to_head` (4x4, camera object -> head object space, Blender's camera frame: -Z forward, +Y up),
  images uint8 [H, W, C] top row first.
Long work runs in a FitJob: a worker thread (the native calls release the GIL) with a cancel event and a
progress snapshot the UI polls; the same job runs inline for headless scripts (`run_sync`). Nothing here
touches bpy, so a cancelled or failed fit cannot change the scene: results are applied by the caller.
"""
import os
import struct
import threading
import time
import zlib

import numpy as np

from . import native

MODEL_POINTS = 100          # the model's strands have 100 points
ROOT_SNAP_MAX = 0.01        # m: a root farther than this from our scalp is not "on the head"
MIN_STRAND_LENGTH = 0.002   # m: shorter strands (e.g. bald strands collapsed onto their root) are not targets


# ---- Fit to Curves ----
class CurvesTarget:
    """What fit3d fits: strands (perm.Strands, 100 points each, our head's frame), roots [K, 3] float32 (theirs
    on our scalp), index [K] (the Curves' strands they came from), report (counts for the user)."""

    def __init__(self, strands, roots, index, report):
        self.strands, self.roots, self.index, self.report = strands, roots, index, report


def curves_target(points, sizes, head, snap_max=ROOT_SNAP_MAX):
    """Target strands for fit3d from Curves data: drop degenerate strands, snap roots onto our scalp
    (the whole strand moves with its root), resample to 100 points.

    points [P, 3] float32, sizes [C] int (our head's object space, metres). Returns a CurvesTarget. Raises
    ValueError when no strand is usable or the roots are not on our head."""
    perm = native.load()
    pts = np.ascontiguousarray(points, np.float32).reshape(-1, 3)
    sizes = np.asarray(sizes, np.int64).ravel()
    if len(sizes) == 0 or sizes.sum() != len(pts):
        raise ValueError("the curves object has no strands (or its sizes do not match its points)")
    if not np.isfinite(pts).all():
        raise ValueError("the curves have non-finite points")
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1) if len(pts) > 1 else np.zeros(0)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    lengths = cum[offsets[1:] - 1] - cum[offsets[:-1]]
    keep = (sizes >= 2) & (lengths >= MIN_STRAND_LENGTH)
    if not keep.any():
        raise ValueError("no strand is longer than %.0f mm" % (1000 * MIN_STRAND_LENGTH))
    roots = pts[offsets[:-1]]
    q, dist, face = head.closest_point(np.ascontiguousarray(roots))
    on_scalp = (np.asarray(dist) <= snap_max) & (np.asarray(face) < head.num_scalp_faces)
    usable = keep & on_scalp
    if usable.sum() == 0 or on_scalp[keep].mean() < 0.5:
        med = float(np.median(np.asarray(dist)[keep]))
        raise ValueError("the strands' roots are not on our head's scalp (median %.1f mm away, "
                         "%d of %d within %.0f mm): put the groom on the Perm head, or make its Surface the head it "
                         "grows on" % (
                             1000 * med, int(usable.sum()), int(keep.sum()), 1000 * snap_max))
    idx = np.nonzero(usable)[0]
    shift = (np.asarray(q, np.float32) - roots)  # snap: move every strand by its root's offset
    parts = []
    for i in idx:
        a, b = offsets[i], offsets[i + 1]
        parts.append(pts[a:b] + shift[i])
    sz = sizes[idx].astype(np.int32)
    s = perm.Strands(np.ascontiguousarray(np.concatenate(parts), np.float32),
                     np.concatenate([[0], np.cumsum(sz)]).astype(np.int32))
    s = perm.hair.resample(s, MODEL_POINTS)
    report = {"strands": int(len(sizes)), "used": int(len(idx)), "short": int((~keep).sum()),
              "off_scalp": int((keep & ~on_scalp).sum()),
              "max_snap_mm": float(1000 * np.asarray(dist)[idx].max()) if len(idx) else 0.0}
    return CurvesTarget(s, np.ascontiguousarray(np.asarray(q, np.float32)[idx]), idx, report)


def pull_to_template(points, sizes, user_head, name="the head", snap_max=ROOT_SNAP_MAX):
    """A groom grown on a user's head (points [P, 3] float32 + sizes [C], the head mesh's object space and
    units) pulled onto our head (perm.UserHead.pull_strands): (points [C' * 100, 3] in our head's frame, sizes
    [C'] all 100, user_roots [C', 3], index [C'] into the curves). Left out: strands of fewer than two points and
    those whose root is off the user's mesh (farther than snap_max, in metres of our head); curves_target then
    drops the short ones and those off the scalp. ValueError when most roots are off the mesh."""
    perm = native.load()
    pts = np.ascontiguousarray(points, np.float32).reshape(-1, 3)
    sizes = np.asarray(sizes, np.int64).ravel()
    if len(sizes) == 0 or sizes.sum() != len(pts):
        raise ValueError("the curves object has no strands (or its sizes do not match its points)")
    if not np.isfinite(pts).all():
        raise ValueError("the curves have non-finite points")
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    two = sizes >= 2
    if not two.any():
        raise ValueError("no strand has two points")
    # Roots on the mesh here; whether on its scalp is judged on our head (curves_target: a root off the scalp
    # maps off ours, and a root on a scalp border has a non-scalp face as its closest one on either head).
    _, dist, _ = user_head.closest_point(np.ascontiguousarray(pts[offsets[:-1]]))
    scale = float(user_head.registration["scale"])  # user units per metre of our head
    near = np.asarray(dist) <= snap_max * scale
    if near[two].mean() < 0.5:
        raise ValueError("the strands' roots are not on the scalp of %s (median %.3g of its units away, %d of %d "
                         "on it): the groom must grow on the head it is attached to" % (
                             name, float(np.median(np.asarray(dist)[two])), int((near & two).sum()),
                             int(two.sum())))
    index = np.flatnonzero(two & near)
    parts = [pts[offsets[i]:offsets[i + 1]] for i in index]
    sz = sizes[index].astype(np.int32)
    s = perm.hair.resample(perm.Strands(np.ascontiguousarray(np.concatenate(parts), np.float32),
                                   np.concatenate([[0], np.cumsum(sz)]).astype(np.int32)), MODEL_POINTS)
    grid = np.array(np.asarray(s.points, np.float32).reshape(len(index), MODEL_POINTS, 3))
    user_roots = grid[:, 0].copy()
    user_head.pull_strands(grid)
    return grid.reshape(-1, 3), np.full(len(index), MODEL_POINTS, np.int64), user_roots, index


def fit_curves(model, target, progress=None, cancel=None, **options):
    """Model.fit3d on target strands; returns a dict: theta, beta (W+), errors (m, 1/m), best_step, seconds,
    cancelled. progress(fraction, text); cancel: threading.Event."""
    def cb(step, total, loss):
        if progress is not None:
            progress(step / max(total, 1), "step %d/%d  loss %.5f" % (step, total, loss))
        return not (cancel is not None and cancel.is_set())
    r = model.fit3d(target, progress=cb, **options)
    return {"theta": np.asarray(r.theta, np.float32), "beta": np.asarray(r.beta, np.float32),
            "position_error": float(r.position_error), "curvature_error": float(r.curvature_error),
            "initial_position_error": float(r.initial_position_error),
            "initial_curvature_error": float(r.initial_curvature_error),
            "best_step": int(r.best_step), "seconds": float(r.seconds), "cancelled": bool(r.cancelled),
            "started_at_centre": bool(r.started_at_centre)}


def curves_report(r):
    return ("position error %.2f mm (start %.2f mm%s), curvature error %.3f /m (start %.3f), %.1f s" % (
        1000 * r["position_error"], 1000 * r["initial_position_error"],
        ", the nearest style" if r.get("started_at_centre") else "", r["curvature_error"],
        r["initial_curvature_error"], r["seconds"]))


# ---- cameras ----
def camera_from_pose(cam_to_head, width, height, lens_mm, sensor_width_mm, sensor_height_mm=24.0,
                     sensor_fit="AUTO", shift_x=0.0, shift_y=0.0):
    """perm.Camera of a Blender camera: cam_to_head 4x4 (camera object -> head object space; rotation part
    orthonormal), render size (pixels), lens and sensor (mm), sensor fit, lens shift (in units of the larger
    image side)."""
    perm = native.load()
    M = np.asarray(cam_to_head, np.float64).reshape(4, 4)
    if not np.isfinite(M).all():
        raise ValueError("camera: its transform is not finite")
    A = M[:3, :3]
    scale = np.linalg.norm(A, axis=0)
    if (scale < 1e-9).any():
        raise ValueError("camera: its transform is degenerate (zero scale)")
    Rc = A / scale  # camera-to-head rotation (scale on a camera object does not change what it sees)
    if abs(np.linalg.det(Rc) - 1.0) > 1e-3 or np.abs(Rc.T @ Rc - np.eye(3)).max() > 1e-3:
        raise ValueError("camera: its transform relative to the head is sheared or mirrored (apply the head's "
                         "scale and rotation, or unparent the camera)")
    W, H = int(width), int(height)
    if not (1 <= W <= 16384 and 1 <= H <= 16384):
        raise ValueError("camera: render size %dx%d: expected 1..16384 pixels" % (W, H))
    if not (lens_mm > 0 and sensor_width_mm > 0 and sensor_height_mm > 0):
        raise ValueError("camera: expected a perspective camera with lens and sensor > 0 mm")
    fit = sensor_fit if sensor_fit in ("AUTO", "HORIZONTAL", "VERTICAL") else "AUTO"
    if fit == "AUTO":
        f = lens_mm / sensor_width_mm * max(W, H)
    elif fit == "HORIZONTAL":
        f = lens_mm / sensor_width_mm * W
    else:
        f = lens_mm / sensor_height_mm * H
    c = perm.Camera()
    c.width, c.height = W, H
    c.fx = c.fy = float(f)
    c.cx = W / 2.0 - float(shift_x) * max(W, H)  # a shift to the right moves the image's centre left
    c.cy = H / 2.0 + float(shift_y) * max(W, H)  # v points down
    R = Rc.T
    c.R = R.astype(np.float32)
    c.t = (-R @ M[:3, 3]).astype(np.float32)
    c.validate("camera")
    return c


def check_camera_sees_head(camera, head):
    """Raise ValueError if the camera looks away from the head or the head is outside the image. head: a
    perm.Head, or the head's points (N, 3) (e.g. its bounding box) in the camera's frame."""
    v = np.asarray(getattr(head, "vertices", head), np.float32).reshape(-1, 3)
    camera.check_in_view(v.min(0), v.max(0))


def template_from_user(registration):
    """4x4 float64: a user head's frame -> our head's, the inverse of the registration's similarity
    (x_user = scale * R x_ours + t). A camera moved by it sees the same image (a uniform scale about nothing
    changes a perspective view); the registration's smooth field is what it leaves out."""
    s = float(registration["scale"])
    R = np.asarray(registration["rotation"], np.float64).reshape(3, 3)
    t = np.asarray(registration["translation"], np.float64)
    M = np.eye(4)
    M[:3, :3] = R.T / s
    M[:3, 3] = -R.T @ t / s
    return M


# ---- Fit to Image ----
def mask_from(image, mask=None):
    """uint8 [H, W] hair mask: the separate mask image's alpha (when it has a varying one) or first channel,
    else the image's alpha. Raises ValueError naming what is wrong (size, empty, full, no alpha)."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or img.size == 0:
        raise ValueError("image: expected a decoded 8-bit image")
    H, W = img.shape[:2]
    if mask is None:
        if img.ndim != 3 or img.shape[2] not in (2, 4):
            raise ValueError("image: has no alpha channel; give a mask image")
        m = img[..., -1]
        if (m == 255).all():
            raise ValueError("image: its alpha is opaque everywhere; give a mask image (or an image whose alpha "
                             "is the hair)")
        what = "image alpha"
    else:
        mk = np.asarray(mask)
        if mk.dtype != np.uint8 or mk.ndim not in (2, 3) or mk.size == 0:
            raise ValueError("mask: expected a decoded 8-bit image")
        if mk.shape[:2] != (H, W):
            raise ValueError("mask: its size %dx%d differs from the image's %dx%d" % (
                mk.shape[1], mk.shape[0], W, H))
        if mk.ndim == 3 and mk.shape[2] in (2, 4) and (mk[..., -1] != 255).any():
            m = mk[..., -1]
        else:
            m = mk if mk.ndim == 2 else mk[..., 0]
        what = "mask"
    on = int((m > 127).sum())
    if on < 16:
        raise ValueError("%s: the mask is empty (%d hair pixels)" % (what, on))
    if on == m.size:
        raise ValueError("%s: the mask covers the whole image" % what)
    return np.ascontiguousarray(m, np.uint8)


def fit_image(model, roots, camera, image, mask, progress=None, cancel=None, **options):
    """Model.fit_image; returns its dict (theta, beta, best/initial terms incl. iou, cancelled, seconds).
    progress(fraction, text); cancel: threading.Event."""
    def cb(step, total, terms):
        if progress is not None:
            progress(step / max(total, 1), "step %d/%d  IoU %.3f  loss %.4f" % (step, total, terms["iou"],
                                                                              terms["total"]))
        return not (cancel is not None and cancel.is_set())
    return model.fit_image(roots, camera, image, mask, progress=cb, **options)


def image_report(r):
    return "IoU %.3f -> %.3f%s, loss %.4f -> %.4f (best step %d, %.1f s)" % (
        r["initial"]["iou"], r["best"]["iou"], " (from the best style)" if r.get("started_at_centre") else "",
        r["initial"]["total"], r["best"]["total"], r["best_step"], r["seconds"])


# ---- Render Conditions ----
CONDITION_NAMES = ("mask", "depth", "lines", "orientation")


def render_conditions(strands, camera, head=None, radius_px=1.5):
    """dict name -> uint8 image (H, W[, 3]) for mask, depth, lines, orientation (perm.fit.render_conditions)."""
    perm = native.load()
    d = perm.fit.render_conditions(strands, camera, radius_px=float(radius_px), head=head)
    return {k: np.asarray(d[k]) for k in CONDITION_NAMES}


def write_conditions(directory, images):
    """Write <directory>/{mask,depth,lines,orientation}.png; returns the paths."""
    os.makedirs(directory, exist_ok=True)
    paths = []
    for k in CONDITION_NAMES:
        p = os.path.join(directory, k + ".png")
        write_png(p, images[k])
        paths.append(p)
    return paths


def write_png(path, image):
    """8-bit PNG of a uint8 array (H, W) grey, (H, W, 3) RGB or (H, W, 4) RGBA, top row first."""
    a = np.ascontiguousarray(image, np.uint8)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[2] not in (1, 2, 3, 4) or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError("write_png: %s: expected (H, W[, 1..4]) uint8" % path)
    h, w, c = a.shape
    colour = {1: 0, 2: 4, 3: 2, 4: 6}[c]
    raw = b"".join(b"\x00" + a[i].tobytes() for i in range(h))  # filter type 0 on every row

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xffffffff)
    data = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, colour, 0, 0, 0)) +
            chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))
    native.require().io.write_file_atomic(path, data)  # the file there survives a failed write
    return path


# ---- running long work ----
class FitJob:
    """A fit in a worker thread: `start()`; the UI polls `fraction`, `text`, `done`; `cancel()` asks it to
    stop (the progress callback returns False at the next step). `result` / `error` when done. `run_sync()`
    runs the same work inline. work(progress, cancel) -> result."""

    def __init__(self, work, cancel_after=0):
        self._work = work
        self.cancel_event = threading.Event()
        self.fraction = 0.0
        self.text = ""
        self.result = None
        self.error = None
        self.done = False
        self.started = None
        self._steps = 0
        self._cancel_after = int(cancel_after)  # tests: cancel after n progress calls (0 = never)
        self._thread = None

    def _progress(self, fraction, text):
        self.fraction, self.text = float(fraction), text
        self._steps += 1
        if self._cancel_after and self._steps >= self._cancel_after:
            self.cancel_event.set()

    def _run(self):
        try:
            self.result = self._work(self._progress, self.cancel_event)
        except Exception as err:  # reported by the UI; the scene is untouched
            self.error = err
        finally:
            self.done = True

    def start(self):
        self.started = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="perm-fit", daemon=True)
        self._thread.start()
        return self

    def run_sync(self):
        self.started = time.monotonic()
        self._run()
        return self

    def cancel(self):
        self.cancel_event.set()

    def join(self, timeout=None):
        if self._thread is not None:
            self._thread.join(timeout)
        return self.done

    @property
    def cancelled(self):
        return self.cancel_event.is_set() or bool(isinstance(self.result, dict) and self.result.get("cancelled"))
