"""Operators (bpy layer). Every failure is reported with self.report({'ERROR'}, message) and CANCELLED:
bad model files, bad parameters, a missing native module never raise into Blender."""
import os
import random

import bpy
from bpy.props import BoolProperty, EnumProperty, FloatProperty, IntProperty, StringProperty

from . import api, hair, live, props, scene
from .core import native
from .modal import BackgroundJob
from .core.model import MAX_DIRECTIONS

ERRORS = (ValueError, RuntimeError, OSError, KeyError)


def _active_hair(context):
    obj = context.active_object
    return obj if hair.is_perm_hair(obj) else None


class _HairOp:
    @classmethod
    def poll(cls, context):
        return _active_hair(context) is not None

    def _regen(self, obj, changed):
        """Apply the panel's settings (changed: the fields to treat as changed; None: those that differ from the
        stored ones). Reports what the update replaced (a fitted haircut, transferred curls)."""
        old = obj["perm_params"]
        try:
            params = props.props_to_params(obj.perm_hair_settings)
            res = hair.set_params(obj, params, changed)
            obj["perm_error"] = ""
        except ERRORS as err:
            obj["perm_params"] = old
            obj["perm_error"] = str(err)
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        if res.note:
            self.report({"INFO"}, "Perm Hair: %s" % res.note)
        return {"FINISHED"}


class PERM_OT_add_hair(BackgroundJob, bpy.types.Operator):
    """Add Perm hair on the selected mesh (any head or character: our head is registered onto it), or on our head"""
    bl_idname = "perm.add_hair"
    bl_label = "Perm Hair"
    bl_options = {"REGISTER", "UNDO"}

    seed_theta: IntProperty(name="Seed θ", min=0, default=0)
    seed_beta: IntProperty(name="Seed β", min=0, default=0)
    roots: IntProperty(name="Density", min=1000, max=100000, default=10000)
    points: IntProperty(name="Points", min=4, max=100, default=32)
    model_path: StringProperty(name="Model", subtype="FILE_PATH", default="")

    def prepare(self, context):
        sel = context.active_object
        # The selected mesh, whatever it is (our head, a user's head or character); nothing selected (an active
        # object that is not selected does not count, as in Blender's own operators): ours.
        surface = sel if sel is not None and sel.type == "MESH" and sel.select_get() else None
        name = surface.name if surface is not None else None
        model_path = bpy.path.abspath(self.model_path) if self.model_path else ""
        work, inputs = None, None
        if surface is not None and not scene.is_our_head(surface):
            inputs = scene.HeadInputs(surface)  # read on the main thread; a mesh seen before needs no fit
            if inputs.cached() is None:
                def work(progress, cancel):  # the registration (seconds for a large mesh): in the worker
                    try:
                        return inputs.register(lambda stage, done: (
                            progress(done, "registering our head onto %s: %s" % (inputs.name, stage)),
                            not cancel.is_set())[1])
                    except ValueError as err:  # no head: say how to get hair on ours instead
                        raise ValueError("%s (select a head mesh, or deselect everything to add hair on our "
                                         "head)" % err) from None

        def apply(context, registered):
            surf = bpy.data.objects.get(name) if name is not None else None
            if name is not None and surf is None:
                raise ValueError("the mesh %r is gone" % name)
            if inputs is not None:
                scene.attach_head(surf, registered or inputs.register(), inputs)
            obj = api.generate(seed_theta=self.seed_theta, seed_beta=self.seed_beta, roots=self.roots,
                               points=self.points, model_path=model_path, surface=surf)
            for o in context.view_layer.objects:
                o.select_set(False)
            obj.select_set(True)
            context.view_layer.objects.active = obj
            if surf is not None and not scene.is_our_head(surf):
                return "on %s: %s" % (surf.name, scene.head_of(surf).text)
            return "%d strands" % self.roots

        return work, apply, "Perm Hair"


class PERM_OT_measure_semantic(BackgroundJob, bpy.types.Operator):
    """Find the semantic sliders (Length, Volume, Fringe, Parting side, Curl amount, Curl size) of the active hair's
    model on its own samples (about 20 s; cached per model file)"""
    bl_idname = "perm.measure_semantic"
    bl_label = "Measure Semantic Sliders"

    samples: IntProperty(name="Samples", min=24, max=2000, default=96)
    leak_samples: IntProperty(name="Leakage samples", min=4, max=500, default=24)

    @classmethod
    def poll(cls, context):
        return _active_hair(context) is not None

    def prepare(self, context):
        from .core import semantic
        from .core.model import get_model
        obj = _active_hair(context)
        if obj is None:
            raise ValueError("select a Perm hair object")
        entry = get_model(hair.get_params(obj).model_path)
        found = semantic.cached(entry)
        opts = dict(samples=self.samples, leak_samples=min(self.leak_samples, self.samples))

        def work(progress, cancel):
            return semantic.measure(entry, progress=lambda f, t: (progress(f, t), not cancel.is_set())[1], **opts)

        def apply(context, sliders):
            sliders = found if sliders is None else sliders
            if found is None:
                semantic.store(entry, sliders, **opts)
            for area in getattr(context.screen, "areas", ()):
                area.tag_redraw()
            return "; ".join("%s %+.2g%s" % (s.name, s.per_step, s.unit) for s in sliders)

        return (None if found is not None else work), apply, "Semantic sliders"


class PERM_OT_update(_HairOp, bpy.types.Operator):
    """Regenerate the hair from the panel's settings now"""
    bl_idname = "perm.update"
    bl_label = "Update Hair"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        obj = _active_hair(context)
        live.cancel(obj)
        # The panel's values against the stored ones: an unchanged panel regenerates the stored latents as they are.
        return self._regen(obj, None)


class PERM_OT_random(_HairOp, bpy.types.Operator):
    """New random seed for the haircut (θ) or the curls (β): replaces a fitted, transferred or imported one"""
    bl_idname = "perm.random"
    bl_label = "Random"
    bl_options = {"REGISTER", "UNDO"}

    which: EnumProperty(items=[("THETA", "θ", "haircut"), ("BETA", "β", "curls")], default="THETA")
    seed: IntProperty(name="Seed", default=-1, description="-1 = draw one")

    def execute(self, context):
        obj = _active_hair(context)
        s = obj.perm_hair_settings
        seed = self.seed if self.seed >= 0 else random.randrange(0, 2 ** 31 - 1)
        props._muted[0] += 1
        try:
            if self.which == "THETA":
                s.seed_theta = seed
            else:
                s.seed_beta = seed
        finally:
            props._muted[0] -= 1
        return self._regen(obj, {"seed_theta"} if self.which == "THETA" else {"seed_beta"})


class PERM_OT_reset(_HairOp, bpy.types.Operator):
    """Sliders back to 0: the hair as its seed, fit, transfer or import made it"""
    bl_idname = "perm.reset"
    bl_label = "Reset"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        obj = _active_hair(context)
        s = obj.perm_hair_settings
        props._muted[0] += 1
        try:
            s.theta_sliders = [0.0] * MAX_DIRECTIONS
            s.beta_sliders = [0.0] * MAX_DIRECTIONS
        finally:
            props._muted[0] -= 1
        return self._regen(obj, {"theta_sliders", "beta_sliders"})


def _other_hair(context, obj):
    others = [o for o in context.selected_objects if o is not obj and hair.is_perm_hair(o)]
    return others[0] if len(others) == 1 else None


class PERM_OT_transfer_curls(_HairOp, bpy.types.Operator):
    """Give the active Perm hair the curls (β) of the other selected Perm hair; its haircut stays"""
    bl_idname = "perm.transfer_curls"
    bl_label = "Transfer Curls"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        obj = _active_hair(context)
        src = _other_hair(context, obj)
        if src is None:
            self.report({"ERROR"}, "Transfer Curls: select exactly one other Perm hair object (the source)")
            return {"CANCELLED"}
        try:
            api.transfer_curls(obj, src)
        except ERRORS as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        return {"FINISHED"}


class PERM_OT_interpolate(_HairOp, bpy.types.Operator):
    """Interpolate the active and the other selected Perm hair (θ, β or both), as a new object or keyframes"""
    bl_idname = "perm.interpolate"
    bl_label = "Interpolate"
    bl_options = {"REGISTER", "UNDO"}

    t: FloatProperty(name="t", min=0.0, max=1.0, default=0.5)
    mode: EnumProperty(items=[("both", "Both", ""), ("theta", "Haircut θ", ""), ("beta", "Curls β", "")],
                       default="both")
    keyframes: IntProperty(name="Keyframes", min=0, max=250, default=0,
                           description="0 = one new object at t; n > 0 = a new object keyed over n frames")

    def execute(self, context):
        a = _active_hair(context)
        b = _other_hair(context, a)
        if b is None:
            self.report({"ERROR"}, "Interpolate: select exactly two Perm hair objects")
            return {"CANCELLED"}
        try:
            if self.keyframes:
                api.interpolate_keyframed(a, b, self.keyframes, mode=self.mode)
            else:
                api.interpolate(a, b, self.t, mode=self.mode)
        except ERRORS as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        return {"FINISHED"}


class PERM_OT_bake(_HairOp, bpy.types.Operator):
    """A plain Curves copy detached from the model"""
    bl_idname = "perm.bake"
    bl_label = "Bake"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        hair.bake(_active_hair(context))
        return {"FINISHED"}


class PERM_OT_import_hair(bpy.types.Operator):
    """Import a hair file (.data .hair .ply .obj .bin .npy .npz .usda/.usd) as a Curves object, attached to the
    selected head when its roots lie on it"""
    bl_idname = "perm.import_hair"
    bl_label = "Import Hair"
    bl_options = {"REGISTER", "UNDO"}
    filepath: StringProperty(subtype="FILE_PATH")
    filter_glob: StringProperty(default=";".join("*" + e for e in api.IMPORT_EXTENSIONS), options={"HIDDEN"})
    units: EnumProperty(name="Units", items=[("auto", "Auto", "The file's own units where it says them (.usda), "
                                              "else metres"), ("m", "Metres", ""), ("cm", "Centimetres", ""),
                                             ("mm", "Millimetres", "")], default="auto")
    frame: EnumProperty(name="Frame", items=[("blender", "Blender (+Z up)", "Ours and Blender's: +Z up, face -Y"),
                                             ("perm", "Perm (+Y up)", "The official Perm / USC-HairSalon frame"),
                                             ("usc", "USC", "USC-HairSalon's files")], default="blender")
    points_per_strand: IntProperty(name="Points per Strand", default=0, min=0, max=100000,
                                   description="For files of loose vertices (.ply with no strands, (M, 3) .npy): "
                                               "cut every this many points (0: the file must say)")
    attach: BoolProperty(name="Attach to Head", default=True,
                         description="Attach to the active mesh (or the Perm head) when the roots lie on it")

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def _surface(self, context):
        if not self.attach:
            return None
        obj = context.active_object
        if obj is not None and obj.type == "MESH" and obj.select_get():
            return obj
        return next((o for o in context.scene.objects if scene.is_our_head(o)), None)

    def execute(self, context):
        try:
            obj, note = api.import_hair(bpy.path.abspath(self.filepath), surface=self._surface(context),
                                        units=self.units, frame=self.frame,
                                        points_per_strand=self.points_per_strand)
        except ERRORS as err:
            self.report({"ERROR"}, "Import Hair: %s" % err)
            return {"CANCELLED"}
        for o in context.view_layer.objects:
            o.select_set(False)
        obj.select_set(True)
        context.view_layer.objects.active = obj
        self.report({"INFO"}, "Import Hair: %d strands from %s%s" % (len(obj.data.curves),
                                                                     os.path.basename(self.filepath),
                                                                     "; " + note if note else ""))
        return {"FINISHED"}


class PERM_OT_export(_HairOp, bpy.types.Operator):
    """Export the hair as .data / .hair / .ply / .obj / .bin / .npy / .npz / .usda (native writers), or .abc with
    Blender's Alembic exporter"""
    bl_idname = "perm.export"
    bl_label = "Export Perm Hair"
    filepath: StringProperty(subtype="FILE_PATH")
    filter_glob: StringProperty(default=";".join("*" + e for e in api.HAIR_EXTENSIONS + (".abc",)),
                                options={"HIDDEN"})

    def invoke(self, context, event):
        if not self.filepath:
            self.filepath = bpy.path.ensure_ext(_active_hair(context).name, ".ply")
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        try:
            path = api.export(_active_hair(context), bpy.path.abspath(self.filepath))
        except ERRORS as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        self.report({"INFO"}, "Perm Hair: wrote %s" % path)
        return {"FINISHED"}


CLASSES = (PERM_OT_add_hair, PERM_OT_measure_semantic, PERM_OT_update, PERM_OT_random, PERM_OT_reset, PERM_OT_transfer_curls,
           PERM_OT_interpolate, PERM_OT_bake, PERM_OT_import_hair, PERM_OT_export)
