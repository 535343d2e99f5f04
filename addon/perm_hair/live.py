"""Live updates (bpy layer): property callbacks call ``schedule``; a bpy.app timer coalesces the changes
(core.engine.Debouncer) and regenerates: while changes keep coming only a preview fraction of the strands
(positions in place), once they settle the full hair. ``flush`` runs what is pending now (headless use,
tests). Errors become a message on the object (shown in the panel) and a console line, never a traceback
dialog."""
import json

import bpy

from .core.engine import Debouncer, preview_subset
from .core.params import HairParams

_pending = {}  # object name -> set of changed parameter names
_debounce = Debouncer()
_state = {"last_error": ""}
TOPOLOGY = {"roots", "root_seed", "points", "model_path"}


def schedule(obj, name):
    from . import hair
    if not hair.is_perm_hair(obj):
        return
    _pending.setdefault(obj.name, set()).add(name)
    _debounce.touch()
    if not bpy.app.timers.is_registered(_tick):
        bpy.app.timers.register(_tick, first_interval=0.02, persistent=True)


def _apply(obj, changed, preview):
    from . import hair, props
    old = json.loads(obj["perm_params"])
    try:
        params = props.props_to_params(obj.perm_hair_settings)
        obj["perm_params"] = json.dumps(params.to_dict(), sort_keys=True)
        if preview:
            subset = preview_subset(params.roots, params.preview_fraction)
            # previews keep the stored parameters (the full update stores them)
            res = hair.regenerate(obj, changed, subset=subset)
            obj["perm_params"] = json.dumps(old, sort_keys=True)
        else:
            res = hair.regenerate(obj, changed)
        obj["perm_error"] = ""
        return res
    except (ValueError, RuntimeError, OSError) as err:
        obj["perm_params"] = json.dumps(old, sort_keys=True)  # the hair keeps what it was made with
        obj["perm_error"] = str(err)
        _state["last_error"] = str(err)
        print("Perm Hair:", err)
        return None


def _tick():
    kind = _debounce.due()
    if kind is None:
        return 0.02 if _pending else _stop()
    items = list(_pending.items())
    if kind == "full":
        _pending.clear()
    for name, changed in items:
        obj = bpy.data.objects.get(name)
        if obj is None:
            continue
        if kind == "preview" and changed & TOPOLOGY:
            continue  # a topology change waits for the full update
        _apply(obj, set(changed), preview=(kind == "preview"))
    if kind == "full" and not _pending:
        return _stop()
    return 0.02


def _stop():
    return None


def flush():
    """Run every pending update now, in full (headless scripts and tests). Returns {name: Result}."""
    out = {}
    items = list(_pending.items())
    _pending.clear()
    _debounce.pending = False
    for name, changed in items:
        obj = bpy.data.objects.get(name)
        if obj is not None:
            out[name] = _apply(obj, set(changed), preview=False)
    return out


def pending():
    return {k: set(v) for k, v in _pending.items()}
