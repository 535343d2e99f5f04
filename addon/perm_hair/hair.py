"""Perm hair objects (bpy layer): create, update in place, store and restore latents, edits.

State on the object (ID properties, saved in the .blend, covered by undo):
  perm_params   JSON of core.params.HairParams      perm_theta / perm_beta  flat float32 W+ latents in use
  perm_theta_base / perm_beta_base  flat float32 W+ base latents; perm_theta_origin / perm_beta_origin what set
                them: "seed", "fit", "transfer", "interpolation", "import" or "stored" (a file from before bases)
  perm_shapes   [theta_ws, w_dim, beta_ws, w_dim]   perm_roots flat float32 root positions (N*3), metres
  perm_roots_key [count, seed] the roots were sampled with; perm_hair = 1 marks a Perm hair object
  perm_note     what the last update replaced ("" when nothing), shown in the panel
The latents are the truth: generation always uses the stored θ, β and roots, so reopening a file restores the
identical hair. θ = θ_base + θ sliders, β = β_base + β sliders (core/params.py). Only a new seed (or a new model)
replaces a base that a fit, transfer, interpolation or import set, and says so in perm_note; ψ redraws a seed's
haircut and leaves any other base alone; Reset puts the sliders to 0, back to the base.
"""
import json
import time

import bpy
import numpy as np

from . import curves, scene
from .modal import ERRORS
from .core import engine as core_engine
from .core import native
from .core.model import get_model, head_dir
from .core.params import (HairParams, ROOTS_MAX, ROOTS_MIN, beta_base, theta_base, with_beta_sliders,
                          with_theta_sliders)

SEED = "seed"
ORIGINS = ("seed", "fit", "transfer", "interpolation", "import", "preset", "stored")
# Under a β rule, β is drawn for Seed θ's haircut (core/params.py), so these redraw a seed's curls too;
# transferred, interpolated or fitted curls are kept. ψ and the θ sliders never redraw β.
BETA_RULE_KEYS = {"seed_theta", "beta_rule"}
TOPOLOGY_KEYS = {"roots", "root_seed", "points"}
_WHAT = {"fit": "fitted", "transfer": "transferred", "interpolation": "interpolated", "import": "imported",
         "stored": "stored"}

_engines = {}


def is_perm_hair(obj):
    return obj is not None and obj.type == "CURVES" and bool(obj.get("perm_hair", 0))


def _engine(obj):
    """The object's engine, on the head its surface is (ours, or a registered user mesh)."""
    key = obj.get("perm_uid") or obj.name
    if key not in _engines:
        surface = _surface(obj)
        _engines[key] = core_engine.HairEngine(scene.head_of(surface) if surface is not None and scene.is_head(surface)
                                               else None)
    return _engines[key]


def _floats(obj, key):
    v = obj.get(key)
    if v is None:
        return None
    return np.asarray(v.to_list() if hasattr(v, "to_list") else v, np.float64).astype(np.float32)


def get_params(obj):
    return HairParams.from_json(obj["perm_params"])


def get_latents(obj):
    """(θ [theta_ws, w_dim], β [beta_ws, w_dim], roots [N, 3]) float32 stored on the object."""
    s = [int(x) for x in obj["perm_shapes"]]
    theta = _floats(obj, "perm_theta").reshape(s[0], s[1])
    beta = _floats(obj, "perm_beta").reshape(s[2], s[3])
    roots = _floats(obj, "perm_roots").reshape(-1, 3)
    return theta, beta, roots


def _flat(a):
    # Lists of Python floats become double ID-property arrays: float32 values round-trip exactly.
    return np.asarray(a, np.float32).ravel().tolist()


def get_bases(obj):
    """(θ_base, β_base, θ origin, β origin) stored on the object, or None for a file from before bases."""
    if "perm_theta_base" not in obj or "perm_beta_base" not in obj:
        return None
    s = [int(x) for x in obj["perm_shapes"]]
    return (_floats(obj, "perm_theta_base").reshape(s[0], s[1]), _floats(obj, "perm_beta_base").reshape(s[2], s[3]),
            str(obj.get("perm_theta_origin", "stored")), str(obj.get("perm_beta_origin", "stored")))


def _legacy_bases(obj, entry, params, theta, beta):
    """Bases of a file from before they were stored: the latents less their slider offsets; a seed's own when
    they are what its seed gives (so ψ still redraws it), else "stored" (kept until a new seed)."""
    tb = theta - (with_theta_sliders(entry, np.zeros_like(theta), params))
    bb = beta - (with_beta_sliders(entry, np.zeros_like(beta), params))
    to = SEED if np.allclose(tb, theta_base(entry, params), atol=1e-5) else "stored"
    own = bool(obj.get("perm_beta_own", 1))
    bo = SEED if own and np.allclose(bb, beta_base(entry, params), atol=1e-5) else "stored"
    return tb.astype(np.float32), bb.astype(np.float32), to, bo


def _store(obj, params, theta, beta, roots, roots_key, bases):
    obj["perm_hair"] = 1
    obj["perm_params"] = json.dumps(params.to_dict(), sort_keys=True)
    obj["perm_shapes"] = [int(theta.shape[0]), int(theta.shape[1]), int(beta.shape[0]), int(beta.shape[1])]
    obj["perm_theta"] = _flat(theta)
    obj["perm_beta"] = _flat(beta)
    tb, bb, to, bo = bases
    obj["perm_theta_base"] = _flat(tb)
    obj["perm_beta_base"] = _flat(bb)
    obj["perm_theta_origin"] = to
    obj["perm_beta_origin"] = bo
    obj["perm_roots"] = _flat(roots)
    obj["perm_roots_key"] = [int(roots_key[0]), int(roots_key[1])]
    if "perm_beta_own" in obj:
        del obj["perm_beta_own"]  # replaced by perm_beta_origin


def _write_geometry(obj, result, params, surface):
    """Rewrite positions in place, or rebuild the topology when the curve count or points changed."""
    n, P = len(result.sizes), int(params.points)
    same = len(obj.data.curves) == n and len(obj.data.points) == n * P
    if same:
        curves.set_positions(obj, result.positions)
    else:
        curves.replace_topology(obj, result.positions, result.sizes)
        if surface is not None:
            curves.set_surface_uv(obj, scene.root_uvs(surface, result.positions[::P]))
    curves.set_radius(obj, result.sizes, params.radius)
    return not same


def _surface(obj):
    s = obj.data.surface
    return s if s is not None and s.type == "MESH" else None


def _latents_for(obj, entry, params, changed, theta=None, beta=None, origin=None):
    """(θ, β, bases, note, params) after the changes: see the module docstring. theta / beta: new bases set
    by an edit (origin names it), with the sliders of that latent put back to 0."""
    changed = set(changed)
    th, be, _ = get_latents(obj)
    bases = get_bases(obj)
    shapes_ok = th.shape == (entry.model.theta_ws, entry.model.w_dim) and be.shape == (entry.model.beta_ws,
                                                                                      entry.model.w_dim)
    if bases is None and shapes_ok and "model_path" not in changed:
        bases = _legacy_bases(obj, entry, params, th, be)
    notes = []
    if bases is None or not shapes_ok or "model_path" in changed:
        if bases is not None and (bases[2] != SEED or bases[3] != SEED):
            notes.append("a new model: the haircut and curls are its seeds' own again")
        bases = (theta_base(entry, params), beta_base(entry, params), SEED, SEED)
    tb, bb, to, bo = bases
    if "seed_theta" in changed:
        if to != SEED:
            notes.append("Seed θ replaced the %s haircut" % _WHAT.get(to, to))
        tb, to = theta_base(entry, params), SEED
    elif "truncation" in changed and to == SEED:
        tb = theta_base(entry, params)
    if "seed_beta" in changed:
        if bo != SEED:
            notes.append("Seed β replaced the %s curls" % _WHAT.get(bo, bo))
        bb, bo = beta_base(entry, params), SEED
    elif bo == SEED and changed & BETA_RULE_KEYS:
        bb = beta_base(entry, params)
    if theta is not None:
        tb, to = np.asarray(theta, np.float32), origin
        params.theta_sliders = [0.0] * len(params.theta_sliders)
    if beta is not None:
        bb, bo = np.asarray(beta, np.float32), origin
        params.beta_sliders = [0.0] * len(params.beta_sliders)
    th = with_theta_sliders(entry, tb, params)
    be = with_beta_sliders(entry, bb, params)
    return th, be, (tb, bb, to, bo), "; ".join(notes), params


def regenerate(obj, changed=None, subset=None, theta=None, beta=None, origin="stored"):
    """Regenerate the hair of `obj` from its stored state; changed = parameter names that changed since the
    last generate (None: nothing changed, just rebuild from the stored latents). subset: preview strands
    (nothing is stored). theta / beta: new base latents from an edit (origin: "fit", "transfer",
    "interpolation", "import"); their sliders go back to 0. Returns the core Result (ms timings in result.ms,
    result.rebuilt, result.note: what the update replaced, "" when nothing)."""
    if origin not in ORIGINS:
        raise ValueError("regenerate: origin must be one of %s, got %r" % (", ".join(ORIGINS), origin))
    t0 = time.perf_counter()
    params = get_params(obj)
    entry = get_model(params.model_path)
    changed = set(changed or ())
    _, _, roots = get_latents(obj)
    key = [int(k) for k in obj.get("perm_roots_key", (0, 0))]
    eng = _engine(obj)
    if changed & {"roots", "root_seed"} or key != [params.roots, params.root_seed]:
        roots, _ = core_engine.sample_roots(params.roots, params.root_seed, head=eng.head)
        key = [params.roots, params.root_seed]
    th, be, bases, note, params = _latents_for(obj, entry, params, changed, theta, beta, origin)
    eng.set_roots(roots)
    result = eng.generate(params, theta=th, beta=be, subset=subset, guides=params.show_guides and subset is None)
    result.note = note
    if subset is not None:
        P = int(params.points)
        pos = curves.get_positions(obj).reshape(-1, P, 3)
        pos[subset] = result.positions.reshape(-1, P, 3)
        curves.set_positions(obj, pos.reshape(-1, 3))
        result.rebuilt = False
    else:
        _store(obj, params, th, be, roots, key, bases)
        obj["perm_note"] = note
        result.rebuilt = _write_geometry(obj, result, params, _surface(obj))
        _update_guides(obj, result, params)
        obj["perm_report"] = json.dumps(result.report)
        if theta is not None or beta is not None:
            _notify(obj, params)  # the edit zeroed sliders: the panel mirrors them
    obj.data.update_tag()
    result.ms["total"] = 1000 * (time.perf_counter() - t0)
    return result


def _update_guides(obj, result, params):
    name = obj.name + " guides"
    g = bpy.data.objects.get(name)
    if not params.show_guides or result.guides is None:
        if g is not None:
            bpy.data.objects.remove(g)
        return
    P = int(params.points)
    sizes = np.full(len(result.guides) // P, P, np.int32)
    if g is None or len(g.data.points) != len(result.guides):
        if g is not None:
            bpy.data.objects.remove(g)
        g = curves.make_curves(name, result.guides, sizes, radius=params.radius * 4,
                               collection=obj.users_collection[0] if obj.users_collection else None)
        g.parent = obj
        g["perm_guides"] = 1
    else:
        curves.set_positions(g, result.guides)


def create(params=None, surface=None, name="Perm Hair", collection=None, theta=None, beta=None,
           origin="interpolation"):
    """A new Perm hair object attached to `surface`: our head (imported when None) or any head mesh (registered
    onto ours, core.heads). theta / beta: its base latents (origin names what made them), else its seeds'.
    Raises ValueError / RuntimeError on bad input (a mesh that is no head says why)."""
    native.require()
    params = (params or HairParams()).validate()
    entry = get_model(params.model_path)
    collection = collection or bpy.context.scene.collection
    if surface is None:
        surface = scene.import_head(head_dir(), collection)
    # Our head, or any mesh: registered (once, cached) so the model's hair lands on it.
    head = scene.head_of(surface) if scene.is_our_head(surface) else scene.make_head(surface)
    roots, _ = core_engine.sample_roots(params.roots, params.root_seed, head=head)
    # Latents given (an interpolation) become the new object's bases, with its sliders at 0.
    if theta is not None:
        params.theta_sliders = [0.0] * len(params.theta_sliders)
    if beta is not None:
        params.beta_sliders = [0.0] * len(params.beta_sliders)
    bases = (theta_base(entry, params) if theta is None else np.asarray(theta, np.float32),
             beta_base(entry, params) if beta is None else np.asarray(beta, np.float32),
             SEED if theta is None else origin, SEED if beta is None else origin)
    th, be = with_theta_sliders(entry, bases[0], params), with_beta_sliders(entry, bases[1], params)
    eng = core_engine.HairEngine(head)
    eng.set_roots(roots)
    result = eng.generate(params, theta=th, beta=be, guides=params.show_guides)
    obj = curves.make_curves(name, result.positions, result.sizes, radius=params.radius, collection=collection)
    obj["perm_uid"] = "%s-%x" % (obj.name, int(time.time() * 1e6))
    _engines[obj["perm_uid"]] = eng
    curves.set_curve_type(obj, "CATMULL_ROM")
    curves.attach(obj, surface, scene.UV_MAP, scene.root_uvs(surface, roots))
    curves.set_material(obj, curves.hair_material())
    _store(obj, params, th, be, roots, (params.roots, params.root_seed), bases)
    obj["perm_note"] = ""
    obj["perm_report"] = json.dumps(result.report)
    _update_guides(obj, result, params)
    _notify(obj, params)  # the property group mirrors the parameters (when the add-on is registered)
    return obj


def set_params(obj, params, changed=None):
    """Store new parameters and regenerate; changed = field names that differ (None: computed)."""
    params = params.validate()
    old_text = obj["perm_params"]
    old = get_params(obj)
    if changed is None:
        a, b = old.to_dict(), params.to_dict()
        changed = {k for k in a if a[k] != b[k]}
    obj["perm_params"] = json.dumps(params.to_dict(), sort_keys=True)
    try:
        return regenerate(obj, changed)
    except Exception:
        obj["perm_params"] = old_text  # a failed update leaves the object as it was
        raise


def bake(obj, name=None):
    """A plain Curves copy of the hair (no model, no perm state), attached to the same surface."""
    new = obj.copy()
    new.data = obj.data.copy()
    new.name = name or obj.name + " baked"
    for k in [k for k in new.keys() if k.startswith("perm_")]:
        del new[k]
    (obj.users_collection[0] if obj.users_collection else bpy.context.scene.collection).objects.link(new)
    return new


# ---- the one writer of an object's Perm state, and who hears of it ----
_listeners = []  # fn(obj, params) called after stored parameters change (props mirrors them into the panel)


def on_params_stored(fn, add=True):
    """Register (add=False: remove) a listener for stored-parameter changes; the layer above (props) listens,
    so this module never imports it."""
    if add and fn not in _listeners:
        _listeners.append(fn)
    elif not add and fn in _listeners:
        _listeners.remove(fn)


def _notify(obj, params):
    for fn in list(_listeners):
        fn(obj, params)


def set_bases(obj, theta, beta, roots=None, origin="fit", settings=None):
    """Give a Perm hair object new base latents (origin: "fit", "import" or "preset"; the sliders go to 0),
    roots and HairParams fields (`settings`), and regenerate it; on failure everything is put back."""
    keys = ("perm_params", "perm_theta", "perm_beta", "perm_roots", "perm_roots_key", "perm_shapes",
            "perm_theta_base", "perm_beta_base", "perm_theta_origin", "perm_beta_origin")
    saved = {k: obj[k] for k in keys if k in obj}
    try:
        if settings:
            params = get_params(obj)
            for k, v in settings.items():
                if not hasattr(params, k):
                    raise ValueError("unknown setting %r" % k)
                setattr(params, k, v)
            params.validate()
            obj["perm_params"] = json.dumps(params.to_dict(), sort_keys=True)
            _notify(obj, params)
        if roots is not None:
            roots = np.ascontiguousarray(roots, np.float32).reshape(-1, 3)
            params = get_params(obj)
            if not ROOTS_MIN <= len(roots) <= ROOTS_MAX:
                raise ValueError("%d roots: a Perm hair object holds %d..%d" % (len(roots), ROOTS_MIN, ROOTS_MAX))
            params.roots = len(roots)
            obj["perm_params"] = json.dumps(params.to_dict(), sort_keys=True)
            obj["perm_roots"] = roots.ravel().tolist()
            obj["perm_roots_key"] = [params.roots, params.root_seed]
            _notify(obj, params)
        res = regenerate(obj, theta=theta, beta=beta, origin=origin)
        if roots is not None and not res.rebuilt and obj.data.surface is not None:
            curves.set_surface_uv(obj, scene.root_uvs(obj.data.surface, roots))  # same count, new places
        return res
    except Exception:
        for k in keys:  # put back what was there, drop what this call added
            if k in saved:
                obj[k] = saved[k]
            elif k in obj:
                del obj[k]
        try:
            _notify(obj, get_params(obj))
            regenerate(obj)
        except ERRORS:
            pass
        raise
