"""Perm hair objects (bpy layer): create, update in place, store and restore latents, edits.

State on the object (ID properties, saved in the .blend, covered by undo):
  perm_params   JSON of core.params.HairParams      perm_theta / perm_beta  flat float32 W+ latents
  perm_shapes   [theta_ws, w_dim, beta_ws, w_dim]   perm_roots flat float32 root positions (N*3), metres
  perm_roots_key [count, seed] the roots were sampled with; perm_hair = 1 marks a Perm hair object
The latents are the truth: generation always uses the stored θ, β and roots, so reopening a file restores the
identical hair. θ-parameters (seed θ, ψ, θ sliders) rewrite θ; β-parameters rewrite β; the rest keep both.
"""
import json
import time

import bpy
import numpy as np

from . import curves, scene
from .core import engine as core_engine
from .core import native
from .core.model import get_model, head_dir
from .core.params import HairParams, theta_latent, beta_latent

THETA_KEYS = {"seed_theta", "truncation", "theta_sliders", "model_path"}
BETA_KEYS = {"seed_beta", "beta_sliders", "model_path"}
# Under a β rule, β is drawn for Seed θ's haircut (core/params.py), so these redraw it too, but only while the
# stored β is the seeds' own ("perm_beta_own"): transferred, interpolated or fitted curls are kept. ψ and the θ
# sliders never redraw it.
BETA_RULE_KEYS = {"seed_theta", "beta_rule"}
TOPOLOGY_KEYS = {"roots", "root_seed", "points"}

_engines = {}


def is_perm_hair(obj):
    return obj is not None and obj.type == "CURVES" and bool(obj.get("perm_hair", 0))


def _engine(obj):
    key = obj.get("perm_uid") or obj.name
    if key not in _engines:
        _engines[key] = core_engine.HairEngine()
    return _engines[key]


def _floats(obj, key):
    v = obj.get(key)
    if v is None:
        return None
    return np.asarray(v.to_list() if hasattr(v, "to_list") else v, np.float64).astype(np.float32)


def get_params(obj):
    return HairParams.from_dict(json.loads(obj["perm_params"]))


def get_latents(obj):
    """(θ [theta_ws, w_dim], β [beta_ws, w_dim], roots [N, 3]) float32 stored on the object."""
    s = [int(x) for x in obj["perm_shapes"]]
    theta = _floats(obj, "perm_theta").reshape(s[0], s[1])
    beta = _floats(obj, "perm_beta").reshape(s[2], s[3])
    roots = _floats(obj, "perm_roots").reshape(-1, 3)
    return theta, beta, roots


def _store(obj, params, theta, beta, roots, roots_key):
    obj["perm_hair"] = 1
    obj["perm_params"] = json.dumps(params.to_dict(), sort_keys=True)
    obj["perm_shapes"] = [int(theta.shape[0]), int(theta.shape[1]), int(beta.shape[0]), int(beta.shape[1])]
    # Lists of Python floats become double ID-property arrays: float32 values round-trip exactly.
    obj["perm_theta"] = np.asarray(theta, np.float32).ravel().tolist()
    obj["perm_beta"] = np.asarray(beta, np.float32).ravel().tolist()
    obj["perm_roots"] = np.asarray(roots, np.float32).ravel().tolist()
    obj["perm_roots_key"] = [int(roots_key[0]), int(roots_key[1])]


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


def regenerate(obj, changed=None, subset=None, theta=None, beta=None):
    """Regenerate the hair of `obj` from its stored state; changed = parameter names that changed since the
    last generate (None: nothing changed, just rebuild from the stored latents). subset: preview strands.
    Returns the core Result (ms timings in result.ms, result.rebuilt)."""
    t0 = time.perf_counter()
    params = get_params(obj)
    entry = get_model(params.model_path)
    th, be, roots = get_latents(obj)
    own = bool(obj.get("perm_beta_own", 0))  # files from before the flag: keep their β
    changed = set(changed or ())
    key = [int(k) for k in obj.get("perm_roots_key", (0, 0))]
    eng = _engine(obj)
    if changed & {"roots", "root_seed"} or key != [params.roots, params.root_seed]:
        roots, _ = core_engine.sample_roots(params.roots, params.root_seed)
        key = [params.roots, params.root_seed]
    if changed & THETA_KEYS:
        th = theta_latent(entry, params)
    if changed & BETA_KEYS or (own and changed & BETA_RULE_KEYS):
        be, own = beta_latent(entry, params), True
    if theta is not None:
        th = np.asarray(theta, np.float32)
    if beta is not None:
        be, own = np.asarray(beta, np.float32), False
    if th.shape != (entry.model.theta_ws, entry.model.w_dim) or be.shape != (entry.model.beta_ws, entry.model.w_dim):
        th, be = theta_latent(entry, params), beta_latent(entry, params)  # the model file changed size
        own = True
    eng.set_roots(roots)
    result = eng.generate(params, theta=th, beta=be, subset=subset, guides=params.show_guides and subset is None)
    if subset is not None:
        P = int(params.points)
        pos = curves.get_positions(obj).reshape(-1, P, 3)
        pos[subset] = result.positions.reshape(-1, P, 3)
        curves.set_positions(obj, pos.reshape(-1, 3))
        result.rebuilt = False
    else:
        _store(obj, params, th, be, roots, key)
        obj["perm_beta_own"] = int(own)
        result.rebuilt = _write_geometry(obj, result, params, _surface(obj))
        _update_guides(obj, result, params)
        obj["perm_report"] = json.dumps(result.report)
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


def create(params=None, surface=None, name="Perm Hair", collection=None, theta=None, beta=None):
    """A new Perm hair object attached to `surface` (our head; imported when None). Raises on bad input."""
    if native.load() is None:
        raise RuntimeError(native.status())
    params = (params or HairParams()).validate()
    entry = get_model(params.model_path)
    collection = collection or bpy.context.scene.collection
    if surface is None:
        surface = scene.import_head(head_dir(), collection)
    elif not scene.is_our_head(surface):
        raise ValueError("Perm hair grows on our head only: %r is not it (add one with Add Perm Hair)" % surface.name)
    roots, _ = core_engine.sample_roots(params.roots, params.root_seed)
    th = theta_latent(entry, params) if theta is None else np.asarray(theta, np.float32)
    be = beta_latent(entry, params) if beta is None else np.asarray(beta, np.float32)
    eng = core_engine.HairEngine()
    eng.set_roots(roots)
    result = eng.generate(params, theta=th, beta=be, guides=params.show_guides)
    obj = curves.make_curves(name, result.positions, result.sizes, radius=params.radius, collection=collection)
    obj["perm_uid"] = "%s-%x" % (obj.name, int(time.time() * 1e6))
    _engines[obj["perm_uid"]] = eng
    curves.set_curve_type(obj, "CATMULL_ROM")
    curves.attach(obj, surface, scene.UV_MAP, scene.root_uvs(surface, roots))
    curves.set_material(obj, curves.hair_material())
    _store(obj, params, th, be, roots, (params.roots, params.root_seed))
    obj["perm_beta_own"] = int(beta is None)
    obj["perm_report"] = json.dumps(result.report)
    _update_guides(obj, result, params)
    from . import props  # the property group mirrors the parameters (absent when the add-on is not registered)
    props.params_to_props(obj, params)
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
