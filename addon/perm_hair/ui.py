"""Panel, preferences and menu entries (bpy layer)."""
import json

import bpy
from bpy.props import StringProperty

from . import fit_ops, hair, props, scene
from .core import native
from .core.model import get_model

ADDON_ID = __package__  # 'perm_hair' (legacy add-on) or 'bl_ext.<repo>.perm_hair' (4.2+ extension)
SLIDER_SOFT = 3.0  # σ: the sliders' soft range; beyond it the panel warns
# What set the base latents the sliders are offsets from (hair.ORIGINS).
_ORIGIN_LABEL = {"seed": "from its seed", "fit": "fitted", "transfer": "transferred", "interpolation": "interpolated",
                 "import": "imported", "preset": "from a preset", "stored": "as stored"}


def _prefs_update(self, context):
    native.set_extra_path(bpy.path.abspath(self.native_path) if self.native_path else "")
    native.load(force=True)


class PermHairPreferences(bpy.types.AddonPreferences):
    bl_idname = ADDON_ID
    native_path: StringProperty(name="Native module folder", subtype="DIR_PATH", default="",
                                description="Folder holding the perm package (e.g. build/python)",
                                update=_prefs_update)

    def draw(self, context):
        layout = self.layout
        msg = native.status()
        if msg:
            box = layout.box()
            box.alert = True
            for line in _wrap(msg):
                box.label(text=line, icon="ERROR" if line is _wrap(msg)[0] else "BLANK1")
        else:
            perm = native.load()
            layout.label(text="Perm native module %s loaded from %s" % (perm.__version__, perm.__file__),
                         icon="CHECKMARK")
            layout.label(text=system_line(perm), icon="MEMORY")
        layout.prop(self, "native_path")


_ISA_WORDS = {"x86-64-v4": "AVX-512", "x86-64-v3": "AVX2+FMA", "x86-64-v2": "SSE4.2", "generic": "generic"}


def system_line(perm):
    """'Kernels: x86-64-v3 (AVX2+FMA), portable build, 8 threads': what the module runs on this CPU."""
    info = getattr(perm, "system_info", None)
    if info is None:
        return "Kernels: unknown (a module from before run-time kernel selection)"
    s = info()
    line = "Kernels: %s (%s), %s build, %d threads" % (s["kernel_isa"], _ISA_WORDS.get(s["kernel_isa"], "?"),
                                                        s["build_arch"], s["max_threads"])
    # Blender loads libgomp before any add-on: its wait policy is the environment Blender started with. Idle
    # threads that spin take the CPU from the others on a busy machine (5-20x slower sliders).
    spins = s.get("omp_spin_count", -1)
    if spins > 0:
        line += "; idle threads spin (start Blender with OMP_WAIT_POLICY=PASSIVE)"
    elif spins == 0:
        line += ", passive waits"
    return line


def _wrap(text, width=70):
    words, lines, cur = text.split(), [], ""
    for w in words:
        if len(cur) + len(w) + 1 > width:
            lines.append(cur)
            cur = w
        else:
            cur = (cur + " " + w).strip()
    return lines + [cur] if cur else lines


def _message(layout, text, icon="ERROR"):
    box = layout.box()
    box.alert = True
    for i, line in enumerate(_wrap(text, 40)):
        box.label(text=line, icon=icon if i == 0 else "BLANK1")


class PERM_PT_hair(bpy.types.Panel):
    bl_label = "Perm Hair"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Perm"

    def draw(self, context):
        layout = self.layout
        msg = native.status()
        if msg:
            _message(layout, msg)
            return
        obj = context.active_object
        if not hair.is_perm_hair(obj):
            layout.label(text="Select a Perm hair object, or:")
            layout.operator("perm.add_hair", icon="OUTLINER_OB_CURVES")
            fit_ops.draw_panel(layout, context)
            return
        s = obj.perm_hair_settings
        if obj.get("perm_error"):
            _message(layout, obj["perm_error"])
        layout.prop(s, "model_path")
        try:
            params = hair.get_params(obj)
            entry = get_model(params.model_path)
        except (ValueError, RuntimeError, OSError) as err:
            _message(layout, str(err))
            return
        col = layout.column(align=True)
        row = col.row(align=True)
        row.prop(s, "seed_theta")
        row.operator("perm.random", text="", icon="FILE_REFRESH").which = "THETA"
        row = col.row(align=True)
        row.prop(s, "seed_beta")
        row.operator("perm.random", text="", icon="FILE_REFRESH").which = "BETA"
        bases = hair.get_bases(obj)
        t_origin, b_origin = (bases[2], bases[3]) if bases else ("stored", "stored")
        if entry.beta_rule is not None:
            col.prop(s, "beta_rule")
            if params.beta_rule and b_origin == hair.SEED:
                try:
                    draws = entry.beta_base(params.seed_beta, params.seed_theta)[1]  # cached by the last update
                except (ValueError, RuntimeError) as err:
                    _message(layout, str(err))
                    draws = 1
                if draws > 1:
                    col.label(text="Curls redrawn for this haircut (%d draws)" % draws, icon="INFO")
        row = col.row()
        row.active = t_origin == hair.SEED  # ψ truncates a seed's haircut; a fitted one is kept as it is
        row.prop(s, "truncation")
        if obj.get("perm_note"):
            layout.label(text=obj["perm_note"], icon="INFO")
        sem = props.semantic_of(s)
        box = layout.box()
        if sem is None:
            box.operator("perm.measure_semantic", icon="DRIVER_DISTANCE")
        else:
            box.label(text="Semantic sliders")
            c = box.column(align=True)
            for i, sl in enumerate(sem):
                c.prop(s, "semantic_%d" % i, text=sl.label(), slider=True)
        box = layout.box()
        box.label(text="Haircut θ: %s" % _ORIGIN_LABEL.get(t_origin, t_origin))
        c = box.column(align=True)
        for i, name in enumerate(entry.theta_names()):
            c.prop(s, "theta_sliders", index=i, text=name, slider=True)
        box = layout.box()
        box.label(text="Curls β: %s" % _ORIGIN_LABEL.get(b_origin, b_origin))
        c = box.column(align=True)
        for i, name in enumerate(entry.beta_names()):
            c.prop(s, "beta_sliders", index=i, text=name, slider=True)
        far = [x for x in list(s.theta_sliders) + list(s.beta_sliders) if abs(x) > SLIDER_SOFT]
        if far:
            layout.label(text="Sliders beyond ±%g σ leave the model's data: the hair may distort" % SLIDER_SOFT,
                         icon="ERROR")
        col = layout.column(align=True)
        col.prop(s, "roots")
        col.prop(s, "points")
        col.prop(s, "radius")
        col.prop(s, "smooth_k")
        col.prop(s, "preview_fraction")
        col.prop(s, "show_guides")
        from . import curves
        if curves.deform_modifier(obj) is not None:
            col.label(text="Follows the head's deformation" if curves.follows(obj) else
                      "Head cannot deform: surface deform off (faster)", icon="MOD_ARMATURE")
        row = layout.row(align=True)
        row.operator("perm.reset")
        row.operator("perm.update")
        layout.separator()
        col = layout.column(align=True)
        col.operator("perm.transfer_curls", icon="MOD_SCREW")
        row = col.row(align=True)
        row.prop(s, "interp_t")
        row.operator("perm.interpolate").t = s.interp_t
        col.operator("perm.bake", icon="OUTLINER_DATA_CURVES")
        col.operator("perm.export", icon="EXPORT")
        fit_ops.draw_panel(layout, context)
        rep = obj.get("perm_report")
        if rep:
            r = json.loads(rep)
            layout.label(text="%d of %d strands (bald %d, short %d)" % (r.get("kept", 0), r.get("roots", 0),
                                                                     r.get("bald", 0), r.get("short", 0)))


def menu_add(self, context):
    self.layout.operator("perm.add_hair", text="Perm Hair", icon="OUTLINER_OB_CURVES")


def menu_export(self, context):
    self.layout.operator("perm.export", text="Perm Hair (.ply/.usda/.obj/.data/.hair/.bin/.npy/.npz/.abc)")


def menu_import(self, context):
    self.layout.operator("perm.import_hair", text="Hair Strands (.ply/.usda/.obj/.data/.hair/.bin/.npy/.npz)")


CLASSES = (PermHairPreferences, PERM_PT_hair)
