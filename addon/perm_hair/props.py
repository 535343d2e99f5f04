"""The Perm panel's properties (bpy layer): one PropertyGroup per object, ``Object.perm_hair_settings``.

Every update callback only records what changed and hands it to ``live`` (timers, debounced); no model code
runs inside a bpy callback. ``params_to_props`` mirrors stored parameters without triggering updates.
"""
import bpy
from bpy.props import BoolProperty, FloatProperty, FloatVectorProperty, IntProperty, PointerProperty, StringProperty

from .core.model import MAX_DIRECTIONS
from .core.params import HairParams, POINTS_MAX, POINTS_MIN, ROOTS_MAX, ROOTS_MIN

_muted = [0]


def _changed(name):
    def update(self, context):
        if _muted[0]:
            return
        from . import live
        obj = self.id_data
        live.schedule(obj, name)
    return update


def semantic_of(settings):
    """The semantic sliders (core.semantic) of the hair's model when measured (shipped or cached), else None.
    Never measures: that is an operator's background job, not a property callback."""
    from . import hair
    from .core import semantic
    from .core.model import get_model
    try:
        return semantic.cached(get_model(hair.get_params(settings.id_data).model_path))
    except (ValueError, RuntimeError, OSError, KeyError):
        return None


def _semantic(index):
    """get/set of semantic slider `index`: a view on the principal sliders (u · sliders), no storage of its own."""
    def get(self):
        sl = semantic_of(self)
        if sl is None or index >= len(sl):
            return 0.0
        return sl[index].value(self.theta_sliders if sl[index].latent == "theta" else self.beta_sliders)

    def set(self, value):
        sl = semantic_of(self)
        if sl is None or index >= len(sl):
            return
        name = "theta_sliders" if sl[index].latent == "theta" else "beta_sliders"
        setattr(self, name, sl[index].set_value(getattr(self, name), value))  # its update schedules the hair
    return get, set


def _semantic_prop(index, name):
    get, set_ = _semantic(index)
    return FloatProperty(name=name, soft_min=-3.0, soft_max=3.0, min=-10.0, max=10.0, get=get, set=set_,
                         description="%s: a direction of the principal sliders found on the model's own samples "
                                     "(one step = one σ-unit; Measure Semantic Sliders for other models)" % name)


class PermHairSettings(bpy.types.PropertyGroup):
    model_path: StringProperty(name="Model", subtype="FILE_PATH", default="",
                               description="Perm model file (.safetensors); empty = the shipped default",
                               update=_changed("model_path"))
    seed_theta: IntProperty(name="Seed θ", min=0, default=0, description="Haircut seed", update=_changed("seed_theta"))
    seed_beta: IntProperty(name="Seed β", min=0, default=0, description="Curl seed", update=_changed("seed_beta"))
    truncation: FloatProperty(name="Truncation ψ", min=0.0, max=2.0, soft_max=1.0, default=0.7,
                              description="How far the haircut strays: 1 samples the model as trained, less keeps "
                                          "it nearer a typical one (the seed's learnt haircut where the model has a "
                                          "kernel θ prior, else the average)",
                              update=_changed("truncation"))
    theta_sliders: FloatVectorProperty(name="θ directions", size=MAX_DIRECTIONS, min=-10, max=10, soft_min=-3,
                                       soft_max=3, default=[0.0] * MAX_DIRECTIONS, update=_changed("theta_sliders"))
    beta_sliders: FloatVectorProperty(name="β directions", size=MAX_DIRECTIONS, min=-10, max=10, soft_min=-3,
                                      soft_max=3, default=[0.0] * MAX_DIRECTIONS, update=_changed("beta_sliders"))
    # Density and points have soft limits only: a value typed beyond them is refused with a message naming the
    # range (HairParams.validate) instead of being clamped in silence.
    roots: IntProperty(name="Density", min=1, soft_min=ROOTS_MIN, soft_max=ROOTS_MAX, default=10000,
                       description="Strands on the scalp (%d..%d)" % (ROOTS_MIN, ROOTS_MAX), update=_changed("roots"))
    root_seed: IntProperty(name="Root seed", min=0, default=0, update=_changed("root_seed"))
    points: IntProperty(name="Points", min=1, soft_min=POINTS_MIN, soft_max=POINTS_MAX, default=32,
                        description="Points per strand (%d..%d)" % (POINTS_MIN, POINTS_MAX), update=_changed("points"))
    radius: FloatProperty(name="Radius", min=1e-6, max=0.01, default=0.0001, precision=5, unit="LENGTH",
                          update=_changed("radius"))
    show_guides: BoolProperty(name="Show guide strands", default=False, update=_changed("show_guides"))
    beta_rule: BoolProperty(name="Keep curls out of the head", default=True,
                            description="Draw β for the haircut of Seed θ: redraw curls that would put strands "
                                        "inside the head, make them too short, kink them or fling them out "
                                        "(the model's β rejection rule). Off: β depends on Seed β alone",
                            update=_changed("beta_rule"))
    preview_fraction: FloatProperty(name="Preview fraction", min=0.01, max=1.0, default=0.25,
                                    description="Share of strands refreshed while dragging",
                                    update=_changed("preview_fraction"))
    smooth_k: IntProperty(name="Smooth k", min=1, max=64, default=64,
                          description="Strand coefficients kept (64 = off; fewer = smoother)", update=_changed("smooth_k"))
    interp_t: FloatProperty(name="t", min=0.0, max=1.0, default=0.5)
    # core.semantic.SLIDERS, in order.
    semantic_0: _semantic_prop(0, "Length")
    semantic_1: _semantic_prop(1, "Volume")
    semantic_2: _semantic_prop(2, "Fringe")
    semantic_3: _semantic_prop(3, "Parting side")
    semantic_4: _semantic_prop(4, "Curl amount")
    semantic_5: _semantic_prop(5, "Curl size")


FIELDS = ("model_path", "seed_theta", "seed_beta", "truncation", "roots", "root_seed", "points", "radius",
          "show_guides", "preview_fraction", "smooth_k", "beta_rule")


def props_to_params(settings):
    d = {k: getattr(settings, k) for k in FIELDS}
    d["theta_sliders"] = [float(x) for x in settings.theta_sliders]
    d["beta_sliders"] = [float(x) for x in settings.beta_sliders]
    d["model_path"] = bpy.path.abspath(d["model_path"]) if d["model_path"] else ""
    return HairParams.from_dict(d)


def params_to_props(obj, params):
    s = getattr(obj, "perm_hair_settings", None)
    if s is None:
        return
    _muted[0] += 1
    try:
        for k in FIELDS:
            setattr(s, k, getattr(params, k))
        s.theta_sliders = list(params.theta_sliders)[:MAX_DIRECTIONS] + [0.0] * (MAX_DIRECTIONS - len(params.theta_sliders))
        s.beta_sliders = list(params.beta_sliders)[:MAX_DIRECTIONS] + [0.0] * (MAX_DIRECTIONS - len(params.beta_sliders))
    finally:
        _muted[0] -= 1


def sync_all():
    """Mirror every Perm hair object's stored parameters into its panel properties: a .blend written without
    the add-on registered (batch.py) or before the add-on was enabled has none, and the panel must not show
    defaults (then write them back over the stored seeds at the next slider change)."""
    from . import hair
    for obj in bpy.data.objects:
        if hair.is_perm_hair(obj) and "perm_params" in obj:
            try:
                params_to_props(obj, hair.get_params(obj))
            except ValueError as err:  # a damaged parameter block: say so on the object, change nothing
                obj["perm_error"] = "stored parameters: %s" % err


@bpy.app.handlers.persistent
def _on_load(_dummy=None):
    sync_all()


def _mirror(obj, params):
    if hasattr(obj, "perm_hair_settings"):
        params_to_props(obj, params)


def _panel_params(obj):
    return props_to_params(obj.perm_hair_settings)


def register():
    from . import hair, live
    bpy.utils.register_class(PermHairSettings)
    bpy.types.Object.perm_hair_settings = PointerProperty(type=PermHairSettings)
    hair.on_params_stored(_mirror)
    live.set_params_source(_panel_params)
    if _on_load not in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.append(_on_load)
    try:
        sync_all()  # the file open when the add-on is enabled
    except AttributeError:  # bpy.data is restricted while Blender registers add-ons at start-up: just after
        bpy.app.timers.register(lambda: sync_all() and None, first_interval=0.0)


def unregister():
    from . import hair, live
    hair.on_params_stored(_mirror, add=False)
    live.set_params_source(None)
    if _on_load in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(_on_load)
    del bpy.types.Object.perm_hair_settings
    bpy.utils.unregister_class(PermHairSettings)
