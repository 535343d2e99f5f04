"""Fit operators, condition renders and parameter files (bpy layer; the work is in core/fitting.py).

* Fit to Curves (perm.fit_curves): the active Curves object (a groom on our head, or one attached to a user's
  head as its Surface) -> a NEW Perm hair object with the fitted θ, β on the target's roots, on the same head.
* Fit to Image (perm.fit_image): the scene camera + an image + a mask (its alpha or a separate file) -> the
  active Perm hair object's θ, β (on a user's head: fitted on ours, the camera through the registration).
* Render Conditions (perm.fit.render_conditions): mask / depth / lines / orientation PNGs of the active Perm hair
  seen by the scene camera.
* Perm parameters (.json ours / .npz official): File > Import / Export on the active Perm hair object.

The fits are modal: the native fit runs in a worker thread (it releases the GIL; the worker never touches
bpy), a timer shows its progress in the status bar, Esc cancels. `synchronous=True` (and any run in
background mode) runs the same job inline. Every input is checked before the long work; on cancel or error
the scene is left as it was (results are applied only after a successful fit) and the operator reports.
"""
import json
import os

import bpy
import numpy as np
from bpy.props import BoolProperty, FloatProperty, IntProperty, StringProperty

from . import curves, hair, scene
from .core import fitting, native
from .modal import BackgroundJob, ERRORS, jobs as _jobs
from .core import engine as core_engine
from .core.model import get_model
from .core.params import ROOTS_MAX, ROOTS_MIN



def _active_hair(context):
    obj = context.active_object
    return obj if hair.is_perm_hair(obj) else None


def _matrix(m):
    return np.array([list(row) for row in m], np.float64)


def _head_object(context, obj=None):
    """Our head: the object's surface when it is our head, else the first one in the scene (None: none)."""
    surf = getattr(getattr(obj, "data", None), "surface", None)
    if surf is not None and scene.is_our_head(surf):
        return surf
    return next((o for o in context.scene.objects if scene.is_our_head(o)), None)


def load_image(path, what):
    """uint8 (H, W, 4) RGBA, top row first, decoded by Blender (PNG, JPEG, ...); the temporary image
    datablock is removed again. ValueError naming `what` and the file when it is missing or does not decode."""
    if not path:
        raise ValueError("%s: no file given" % what)
    path = bpy.path.abspath(path)
    if not os.path.isfile(path):
        raise ValueError("%s: %s: file not found" % (what, path))
    try:
        img = bpy.data.images.load(path, check_existing=False)
    except RuntimeError as err:
        raise ValueError("%s: %s: the image does not decode (%s)" % (what, path, str(err).strip())) from None
    try:
        n = len(img.pixels)  # loads the buffer (the size is 0 x 0 until then, and stays so if it fails)
        w, h = (int(x) for x in img.size)
        if n == 0 or w <= 0 or h <= 0 or n != w * h * img.channels:
            raise ValueError("%s: %s: the image does not decode" % (what, path))
        px = np.empty(w * h * img.channels, np.float32)
        img.pixels.foreach_get(px)
        px = px.reshape(h, w, img.channels)[::-1]  # Blender stores the bottom row first
        if img.channels == 3:
            px = np.concatenate([px, np.ones((h, w, 1), np.float32)], 2)
        elif img.channels == 1:
            px = np.repeat(px, 4, 2)
            px[..., 3] = 1.0
        return np.ascontiguousarray(np.clip(px * 255.0 + 0.5, 0, 255).astype(np.uint8))
    finally:
        bpy.data.images.remove(img)


def _user_head(obj):
    """(the surface object, its core.heads head) when the hair grows on a user's head, else (None, None)."""
    surf = getattr(getattr(obj, "data", None), "surface", None)
    if scene.is_head(surf) and not scene.is_our_head(surf):
        return surf, scene.head_of(surf)
    return None, None


def _bounds(obj):
    """(8, 3) float32: the object's bounding box corners in its object space."""
    return np.array([c[:] for c in obj.bound_box], np.float32)


def scene_camera(context, relative_to, width=None, height=None, frame=None):
    """perm.Camera of the scene camera in `relative_to`'s object space (the hair's = the head's frame), then
    through `frame` (4x4, e.g. a user head's frame to ours) when given. width/height: pixels (default: the
    scene's render size)."""
    sc = context.scene
    cam = sc.camera
    if cam is None or cam.type != "CAMERA":
        raise ValueError("no scene camera: add a camera and make it the active camera")
    if cam.data.type != "PERSP":
        raise ValueError("camera %r: expected a perspective camera, got %s" % (cam.name, cam.data.type))
    r = sc.render
    if width is None:
        width = max(1, int(r.resolution_x * r.resolution_percentage / 100))
        height = max(1, int(r.resolution_y * r.resolution_percentage / 100))
    M = _matrix(relative_to.matrix_world.inverted() @ cam.matrix_world) if relative_to is not None \
        else _matrix(cam.matrix_world)
    if frame is not None:
        M = np.asarray(frame, np.float64) @ M
    d = cam.data
    return fitting.camera_from_pose(M, width, height, d.lens, d.sensor_width, d.sensor_height, d.sensor_fit,
                                    d.shift_x, d.shift_y)


class PERM_OT_fit_curves(BackgroundJob, bpy.types.Operator):
    """Fit Perm parameters to the active Curves object (a groom on a head): a new Perm hair object on that head"""
    bl_idname = "perm.fit_curves"
    bl_label = "Fit to Curves"
    bl_options = {"REGISTER", "UNDO"}

    target: StringProperty(name="Target", default="", description="Curves object (empty = the active one)")
    model_path: StringProperty(name="Model", subtype="FILE_PATH", default="",
                               description="Model file (empty = the target's, when it is Perm hair, else the default)")
    warmup_steps: IntProperty(name="Warm-up steps", min=0, max=100000, default=20)
    steps: IntProperty(name="Steps", min=0, max=100000, default=80)
    roots_per_step: IntProperty(name="Roots per step", min=0, default=2000, description="0 = all")
    learning_rate: FloatProperty(name="Learning rate", min=1e-6, max=10.0, default=0.1,
                                 description="Peak learning rate from the average haircut")
    start_from_prior: BoolProperty(
        name="Start from the nearest style", default=True,
        description="Start at the model's prior haircut nearest the target (one pass per prior centre) instead of "
                    "the average one; the fit then runs at the centre learning rate")
    centre_learning_rate: FloatProperty(name="Centre learning rate", min=1e-6, max=10.0, default=0.05,
                                        description="Peak learning rate from the nearest style (lower recovers "
                                                    "the model's own hair more exactly, higher reaches farther)")
    points: IntProperty(name="Points", min=4, max=100, default=32, description="Points per strand of the new hair")

    @classmethod
    def poll(cls, context):
        return context.active_object is not None and context.active_object.type == "CURVES"

    def prepare(self, context):
        tgt = bpy.data.objects.get(self.target) if self.target else context.active_object
        if tgt is None or tgt.type != "CURVES":
            raise ValueError("select a Curves object to fit (the target)")
        if len(tgt.data.curves) == 0:
            raise ValueError("the Curves object %r has no strands" % tgt.name)
        pts = curves.get_positions(tgt).astype(np.float64)
        sizes = curves.get_sizes(tgt)
        surf = tgt.data.surface
        user_head = surf if scene.is_head(surf) and not scene.is_our_head(surf) else None
        if user_head is not None:
            # A groom on a user's head (its Surface): pulled onto our head, fitted there; the new hair grows on
            # the user's head from the groom's own roots.
            head_obj = user_head
            to_head = _matrix(head_obj.matrix_world.inverted() @ tgt.matrix_world)
            pts = (pts @ to_head[:3, :3].T + to_head[:3, 3]).astype(np.float32)
            pulled, psizes, user_roots, first = fitting.pull_to_template(
                pts, sizes, scene.head_of(head_obj).user, name=repr(head_obj.name))
            t = fitting.curves_target(pulled, psizes, core_engine.get_head())
            roots = np.ascontiguousarray(user_roots[t.index], np.float32)
            t.report["strands"] = int(len(sizes))
            t.report["off_scalp"] += int(len(sizes) - len(first))
            t.index = first[t.index]
        else:
            head_obj = _head_object(context, tgt)
            to_head = _matrix(head_obj.matrix_world.inverted() @ tgt.matrix_world) if head_obj is not None \
                else _matrix(tgt.matrix_world)
            pts = (pts @ to_head[:3, :3].T + to_head[:3, 3]).astype(np.float32)
            t = fitting.curves_target(pts, sizes, core_engine.get_head())
            roots = t.roots
        model_path = bpy.path.abspath(self.model_path) if self.model_path else (
            hair.get_params(tgt).model_path if hair.is_perm_hair(tgt) else "")
        entry = get_model(model_path)
        n = len(roots)
        opts = dict(warmup_steps=self.warmup_steps, steps=self.steps, roots_per_step=self.roots_per_step,
                    learning_rate=self.learning_rate, init_theta_from_prior=self.start_from_prior,
                    centre_learning_rate=self.centre_learning_rate)
        model = entry.model
        label = "Fit to Curves (%d strands)" % n
        target, rep = t.strands, dict(t.report, head="ours" if user_head is None else user_head.name)

        def work(progress, cancel):
            return fitting.fit_curves(model, target, progress, cancel, **opts)

        def apply(context, r):
            from .core.params import HairParams
            p = HairParams(model_path=model_path, points=self.points,
                           roots=min(max(n, ROOTS_MIN), ROOTS_MAX)).validate()
            obj = hair.create(p, surface=head_obj, name=tgt.name + " fit", theta=r["theta"], beta=r["beta"])
            if ROOTS_MIN <= n <= ROOTS_MAX:
                hair.set_bases(obj, r["theta"], r["beta"], roots)  # the target's own roots
            rr = {k: v for k, v in r.items() if k not in ("theta", "beta")}
            rr.update(target=tgt.name, **rep)
            obj["perm_fit"] = json.dumps(rr)
            for o in context.view_layer.objects:
                o.select_set(False)
            obj.select_set(True)
            context.view_layer.objects.active = obj
            return fitting.curves_report(r)

        return work, apply, label


class PERM_OT_fit_image(BackgroundJob, bpy.types.Operator):
    """Fit the active Perm hair's θ, β to an image and hair mask seen by the scene camera"""
    bl_idname = "perm.fit_image"
    bl_label = "Fit to Image"
    bl_options = {"REGISTER", "UNDO"}

    image_path: StringProperty(name="Image", subtype="FILE_PATH", default="")
    mask_path: StringProperty(name="Mask", subtype="FILE_PATH", default="",
                              description="Hair mask image (empty = the image's alpha)")
    warmup_steps: IntProperty(name="Warm-up steps", min=0, max=100000, default=20)
    steps: IntProperty(name="Steps", min=0, max=100000, default=60)
    learning_rate: FloatProperty(name="Learning rate", min=1e-6, max=10.0, default=0.05)
    orientation_weight: FloatProperty(name="Orientation weight", min=0.0, max=100.0, default=0.1)
    penetration: BoolProperty(name="Head penetration term", default=True,
                              description="Keep strands out of the head (builds the head's SDF grid on first use)")
    start_from_prior: BoolProperty(
        name="Start from the best style", default=True,
        description="Start at the model's prior haircut whose render matches the image best (one render per prior "
                    "centre), when it matches better than the hair as it is; the fit then runs at the centre "
                    "learning rate")
    centre_learning_rate: FloatProperty(name="Centre learning rate", min=1e-6, max=10.0, default=0.02,
                                        description="Peak learning rate from the best style")

    @classmethod
    def poll(cls, context):
        return _active_hair(context) is not None

    def invoke(self, context, event):
        if not self.image_path:
            context.window_manager.fileselect_add(self)
            return {"RUNNING_MODAL"}
        return self.execute(context)

    def prepare(self, context):
        obj = _active_hair(context)
        if obj is None:
            raise ValueError("select a Perm hair object")
        image = load_image(self.image_path, "image")
        mask = load_image(self.mask_path, "mask") if self.mask_path else None
        hair_mask = fitting.mask_from(image, mask)  # size, empty, alpha: before any long work
        H, W = hair_mask.shape
        surf, user = _user_head(obj)
        theta, beta, roots = hair.get_latents(obj)
        if user is not None:
            # On a user's head: fitted on ours (where its roots map to), the camera moved by the registration's
            # similarity; what the image sees of the smooth field (a few mm) is left out.
            cam = scene_camera(context, surf, W, H, frame=fitting.template_from_user(user.user.registration))
            roots = user.to_template(roots)
        else:
            cam = scene_camera(context, obj, W, H)
        fitting.check_camera_sees_head(cam, core_engine.get_head())
        params = hair.get_params(obj)
        model = get_model(params.model_path).model
        rgb = np.ascontiguousarray(image[..., :3])
        # push_out on a user's head: the fit renders its hair as the carry onto that head will show it (pushed out
        # of the skin), not as our head would hide it.
        opts = dict(warmup_steps=self.warmup_steps, steps=self.steps, learning_rate=self.learning_rate,
                    orientation_weight=self.orientation_weight, sdf=self.penetration, push_out=user is not None,
                    init_theta_from_prior=self.start_from_prior, centre_learning_rate=self.centre_learning_rate,
                    theta0=theta, beta0=beta)
        name = obj.name

        def work(progress, cancel):
            return fitting.fit_image(model, roots, cam, rgb, hair_mask, progress, cancel, **opts)

        def apply(context, r):
            o = bpy.data.objects.get(name)
            if o is None or not hair.is_perm_hair(o):
                raise ValueError("the Perm hair object %r is gone" % name)
            hair.set_bases(o, r["theta"], r["beta"])
            o["perm_fit"] = json.dumps({"image": bpy.path.abspath(self.image_path), "best": r["best"],
                                        "initial": r["initial"], "best_step": r["best_step"],
                                        "started_at_centre": bool(r.get("started_at_centre")),
                                        "seconds": r["seconds"]})
            return fitting.image_report(r)

        return work, apply, "Fit to Image"


def camera_pose(camera):
    """(4x4 camera object -> head object space, lens_mm, shift_x, shift_y) of a perm.Camera for a Blender camera
    with a 36 mm sensor (fit AUTO) at the camera's resolution. ValueError for non-square pixels."""
    R = np.asarray(camera.R, np.float64).reshape(3, 3)
    t = np.asarray(camera.t, np.float64).reshape(3)
    M = np.eye(4)
    M[:3, :3] = R.T
    M[:3, 3] = -R.T @ t
    W, H = int(camera.width), int(camera.height)
    side = max(W, H)
    if abs(camera.fx - camera.fy) > 1e-4 * max(abs(camera.fx), 1.0):
        raise ValueError("the camera has non-square pixels (fx %.6g, fy %.6g): a Blender camera cannot show that"
                         % (camera.fx, camera.fy))
    lens = float(camera.fx) * 36.0 / side
    return M, lens, (W / 2.0 - float(camera.cx)) / side, (float(camera.cy) - H / 2.0) / side


class PERM_OT_import_camera(bpy.types.Operator):
    """Add the camera of a camera file (the JSON perm fit-image --camera reads) as a Blender camera placed
    relative to the head (the active hair's, the selected one, or ours), made the scene camera"""
    bl_idname = "perm.import_camera"
    bl_label = "Import Perm Camera"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(subtype="FILE_PATH")
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})
    set_scene_camera: BoolProperty(name="Make it the scene camera", default=True)
    set_resolution: BoolProperty(name="Set the render size", default=True,
                                 description="The scene's render resolution from the camera file (100 %)")

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def _head(self, context):
        obj = context.active_object
        surf = getattr(getattr(obj, "data", None), "surface", None) if obj is not None and obj.type == "CURVES" else None
        for cand in (surf, obj):
            if scene.is_head(cand):
                return cand
        return _head_object(context)

    def execute(self, context):
        if native.load() is None:
            self.report({"ERROR"}, native.status())
            return {"CANCELLED"}
        try:
            path = bpy.path.abspath(self.filepath)
            if not os.path.isfile(path):
                raise ValueError("%s: file not found" % path)
            cam = native.load().Camera.load(path)  # ValueError naming the file and the field
            M, lens, shift_x, shift_y = camera_pose(cam)
            head = self._head(context)
            from mathutils import Matrix
            world = (head.matrix_world if head is not None else Matrix.Identity(4)) @ Matrix(M.tolist())
            name = os.path.splitext(os.path.basename(path))[0]
            data = bpy.data.cameras.new(name)
            data.type = "PERSP"
            data.sensor_fit = "AUTO"
            data.sensor_width = 36.0
            data.lens = lens
            data.shift_x, data.shift_y = shift_x, shift_y
            data.clip_start = max(float(cam.near), 1e-4)
            obj = bpy.data.objects.new(name, data)
            context.scene.collection.objects.link(obj)
            obj.matrix_world = world
            if self.set_scene_camera:
                context.scene.camera = obj
            if self.set_resolution:
                r = context.scene.render
                r.resolution_x, r.resolution_y, r.resolution_percentage = int(cam.width), int(cam.height), 100
        except ERRORS as err:
            self.report({"ERROR"}, "Import Perm Camera: %s" % err)
            return {"CANCELLED"}
        self.report({"INFO"}, "Import Perm Camera: %s (%dx%d, %.1f mm) relative to %s" % (
            obj.name, cam.width, cam.height, lens, head.name if head is not None else "the world origin"))
        return {"FINISHED"}


class PERM_OT_render_conditions(bpy.types.Operator):
    """Mask, depth, line and orientation PNGs of the active Perm hair seen by the scene camera"""
    bl_idname = "perm.render_conditions"
    bl_label = "Render Conditions"

    directory: StringProperty(name="Folder", subtype="DIR_PATH", default="")
    radius_px: FloatProperty(name="Strand radius (px)", min=0.3, max=20.0, default=1.5)

    @classmethod
    def poll(cls, context):
        return _active_hair(context) is not None

    def invoke(self, context, event):
        if not self.directory:
            context.window_manager.fileselect_add(self)
            return {"RUNNING_MODAL"}
        return self.execute(context)

    def execute(self, context):
        if native.load() is None:
            self.report({"ERROR"}, native.status())
            return {"CANCELLED"}
        try:
            obj = _active_hair(context)
            if obj is None:
                raise ValueError("select a Perm hair object")
            if not self.directory:
                raise ValueError("no output folder given")
            surf, user = _user_head(obj)
            if user is not None:  # the hair and the user's mesh (the occluder) in the mesh's frame
                cam = scene_camera(context, surf)
                fitting.check_camera_sees_head(cam, _bounds(surf))
                head = user.user
            else:
                cam = scene_camera(context, obj)
                head = core_engine.get_head()
                fitting.check_camera_sees_head(cam, head)
            from . import api
            images = fitting.render_conditions(api.strands_of(obj), cam, head=head, radius_px=self.radius_px)
            paths = fitting.write_conditions(bpy.path.abspath(self.directory), images)
        except ERRORS as err:
            self.report({"ERROR"}, "Render Conditions: %s" % err)
            return {"CANCELLED"}
        self.report({"INFO"}, "Render Conditions: wrote %s (%dx%d)" % (", ".join(os.path.basename(p) for p in paths),
                                                                        cam.width, cam.height))
        return {"FINISHED"}


def _perm_params():
    return native.load_submodule("params")


def _preset_items(self, context):
    from .core import presets
    items = [(name, name + ("" if shipped else " (yours)"), path) for name, path, shipped in presets.list_presets()]
    _preset_items.cache = items or [("", "(no presets)", "")]  # Blender needs the strings kept alive
    return _preset_items.cache


class PERM_OT_preset_apply(bpy.types.Operator):
    """Give the active Perm hair a preset's haircut and curls (its base latents) and look (points, radius,
    smoothing); its roots stay"""
    bl_idname = "perm.preset_apply"
    bl_label = "Apply Preset"
    bl_options = {"REGISTER", "UNDO"}

    preset: bpy.props.EnumProperty(name="Preset", items=_preset_items)
    density: BoolProperty(name="Density too", default=False, description="Also the preset's strand count")

    @classmethod
    def poll(cls, context):
        return _active_hair(context) is not None

    def execute(self, context):
        from .core import presets
        obj = _active_hair(context)
        try:
            if obj is None:
                raise ValueError("select a Perm hair object")
            if not self.preset:
                raise ValueError("no preset chosen (Save Preset makes one)")
            path, _ = presets.find(self.preset)
            params = hair.get_params(obj)
            model = get_model(params.model_path).model
            theta, beta, settings, note = presets.load(path, model, params.model_path)
            look = {k: settings[k] for k in presets.LOOK if k in settings}
            if self.density and "roots" in settings:
                look["roots"] = settings["roots"]
            hair.set_bases(obj, theta, beta, origin="preset", settings=look)
            obj["perm_note"] = note
        except ERRORS + (FileExistsError,) as err:
            self.report({"ERROR"}, "Apply Preset: %s" % err)
            return {"CANCELLED"}
        self.report({"WARNING"} if note else {"INFO"}, "Preset %r applied%s" % (self.preset, (": " + note) if note else ""))
        return {"FINISHED"}


class PERM_OT_preset_save(bpy.types.Operator):
    """Save the active Perm hair's haircut, curls and look as a named preset (in your presets folder)"""
    bl_idname = "perm.preset_save"
    bl_label = "Save Preset"

    name: StringProperty(name="Name", default="")
    overwrite: BoolProperty(name="Overwrite", default=False, description="Replace your preset of that name")

    @classmethod
    def poll(cls, context):
        return _active_hair(context) is not None

    def invoke(self, context, event):
        if not self.name:
            self.name = _active_hair(context).name
        return context.window_manager.invoke_props_dialog(self)

    def execute(self, context):
        from .core import presets
        obj = _active_hair(context)
        try:
            if obj is None:
                raise ValueError("select a Perm hair object")
            params = hair.get_params(obj)
            model = get_model(params.model_path).model
            theta, beta, _ = hair.get_latents(obj)
            settings = {k: getattr(params, k) for k in presets.LOOK + ("roots",)}
            path = presets.save(self.name, model, theta, beta, settings, model_path=params.model_path,
                                overwrite=self.overwrite)
        except ERRORS + (FileExistsError,) as err:
            self.report({"ERROR"}, "Save Preset: %s" % err)
            return {"CANCELLED"}
        self.report({"INFO"}, "Preset %r saved to %s" % (self.name.strip(), path))
        return {"FINISHED"}


class PERM_OT_import_params(bpy.types.Operator):
    """Set the active Perm hair's θ, β (and roots, when the file has them) from a parameter file"""
    bl_idname = "perm.import_params"
    bl_label = "Import Perm Parameters"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(subtype="FILE_PATH")
    filter_glob: StringProperty(default="*.json;*.npz", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        return _active_hair(context) is not None

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        obj = _active_hair(context)
        try:
            if obj is None:
                raise ValueError("select a Perm hair object")
            pp = _perm_params()
            model = get_model(hair.get_params(obj).model_path).model
            path = bpy.path.abspath(self.filepath)
            p = pp.load(path, model)
            theta, beta = pp.wplus(p, model)
            roots = p.roots
            note = p.note
            if roots is not None and not ROOTS_MIN <= len(roots) <= ROOTS_MAX:
                note = "the file's %d roots are outside %d..%d; the object's roots are kept" % (
                    len(roots), ROOTS_MIN, ROOTS_MAX)
                roots = None
            hair.set_bases(obj, theta, beta, roots, origin="import")
        except ERRORS as err:
            self.report({"ERROR"}, "Import Perm Parameters: %s" % err)
            return {"CANCELLED"}
        self.report({"INFO"}, "Perm parameters from %s%s" % (os.path.basename(path), (" (%s)" % note) if note else ""))
        return {"FINISHED"}


class PERM_OT_export_params(bpy.types.Operator):
    """Write the active Perm hair's θ, β, roots, seeds and model identity (.json ours, .npz official)"""
    bl_idname = "perm.export_params"
    bl_label = "Export Perm Parameters"

    filepath: StringProperty(subtype="FILE_PATH")
    filter_glob: StringProperty(default="*.json;*.npz", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        return _active_hair(context) is not None

    def invoke(self, context, event):
        if not self.filepath:
            self.filepath = bpy.path.ensure_ext(_active_hair(context).name, ".json")
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        obj = _active_hair(context)
        try:
            if obj is None:
                raise ValueError("select a Perm hair object")
            pp = _perm_params()
            params = hair.get_params(obj)
            model = get_model(params.model_path).model
            theta, beta, roots = hair.get_latents(obj)
            p = pp.from_model(model, theta, beta, roots, model_path=params.model_path,
                              theta_seed=params.seed_theta, beta_seed=params.seed_beta, root_seed=params.root_seed,
                              truncation=params.truncation)
            p.extra["blender_object"] = obj.name
            path = pp.save(bpy.path.abspath(self.filepath), p, model)
        except ERRORS as err:
            self.report({"ERROR"}, "Export Perm Parameters: %s" % err)
            return {"CANCELLED"}
        self.report({"INFO"}, "Perm parameters written to %s" % path)
        return {"FINISHED"}


def draw_panel(layout, context):
    """The fit buttons in the Perm panel."""
    col = layout.column(align=True)
    obj = context.active_object
    if obj is not None and obj.type == "CURVES":
        col.operator("perm.fit_curves", icon="OUTLINER_DATA_CURVES")
    col.operator("perm.import_camera", icon="CAMERA_DATA")
    if hair.is_perm_hair(obj):
        col.operator("perm.fit_image", icon="IMAGE_DATA")
        col.operator("perm.render_conditions", icon="RENDER_STILL")
        row = col.row(align=True)
        row.operator_menu_enum("perm.preset_apply", "preset", text="Apply Preset", icon="PRESET")
        row.operator("perm.preset_save", text="", icon="ADD")
        row = col.row(align=True)
        row.operator("perm.import_params", text="Import Params", icon="IMPORT")
        row.operator("perm.export_params", text="Export Params", icon="EXPORT")


def menu_import(self, context):
    self.layout.operator("perm.import_params", text="Perm parameters (.json/.npz)")
    self.layout.operator("perm.import_camera", text="Perm camera (.json)")


def menu_export(self, context):
    self.layout.operator("perm.export_params", text="Perm parameters (.json/.npz)")


CLASSES = (PERM_OT_fit_curves, PERM_OT_fit_image, PERM_OT_render_conditions, PERM_OT_import_camera,
           PERM_OT_preset_apply, PERM_OT_preset_save, PERM_OT_import_params, PERM_OT_export_params)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.TOPBAR_MT_file_import.append(menu_import)
    bpy.types.TOPBAR_MT_file_export.append(menu_export)


def unregister():
    for job in list(_jobs):
        job.cancel()
    bpy.types.TOPBAR_MT_file_export.remove(menu_export)
    bpy.types.TOPBAR_MT_file_import.remove(menu_import)
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
