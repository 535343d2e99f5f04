"""Live updates (bpy layer): property callbacks call ``schedule``; a bpy.app timer coalesces the changes
(core.engine.Debouncer) and regenerates: while changes keep coming only a preview fraction of the strands
(positions in place), once they settle the full hair. In background mode (``blender -b``, where timers do not
run while a script does) a change takes effect at once, so headless scripts just set properties. ``flush``
runs what is pending now. Errors become a message on the object (shown in the panel) and a console line, never a
traceback dialog.

Pending changes are keyed by the object's ``perm_uid`` (set at creation, kept in the .blend), so renaming an object
while an update waits does not lose it.
"""
import json

import bpy

from .core.engine import Debouncer, preview_subset

_pending = {}  # perm_uid -> set of changed parameter names
_debounce = Debouncer()
TOPOLOGY = {"roots", "root_seed", "points", "model_path"}
_mode = {"immediate": None}  # None: immediate in background mode only; True / False: forced (tests)
_source = {"params": None}  # fn(obj) -> HairParams from the panel; props registers it (live never imports props)


def set_params_source(fn):
    """The layer above (props) says where the panel's parameters come from: fn(obj) -> HairParams."""
    _source["params"] = fn


def set_immediate(value):
    """Apply changes at once (True), through the debouncing timer (False), or by the mode Blender runs in
    (None: at once in background mode). Returns the previous setting."""
    old = _mode["immediate"]
    _mode["immediate"] = value
    return old


def _immediate():
    return bpy.app.background if _mode["immediate"] is None else bool(_mode["immediate"])


def uid(obj):
    """The object's stable key (given one when an older file's object has none)."""
    key = obj.get("perm_uid")
    if not key:
        import time
        key = obj["perm_uid"] = "%s-%x" % (obj.name, int(time.time() * 1e6))
    return key


def _object(key):
    for obj in bpy.data.objects:
        if obj.get("perm_uid") == key:
            return obj
    return None


def schedule(obj, name):
    from . import hair
    if not hair.is_perm_hair(obj):
        return
    if _immediate():
        _apply(obj, {name}, preview=False)
        return
    _pending.setdefault(uid(obj), set()).add(name)
    _debounce.touch()
    if not bpy.app.timers.is_registered(_tick):
        bpy.app.timers.register(_tick, first_interval=0.02, persistent=True)


def cancel(obj):
    """Forget the updates waiting for obj (an operator is about to apply the panel itself)."""
    _pending.pop(obj.get("perm_uid"), None)


def _apply(obj, changed, preview):
    from . import hair
    old = json.loads(obj["perm_params"])
    try:
        if _source["params"] is None:
            raise RuntimeError("the Perm Hair panel is not registered")
        params = _source["params"](obj)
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
        print("Perm Hair:", err)
        return None


def _tick():
    kind = _debounce.due()
    if kind is None:
        return 0.02 if _pending else None
    items = list(_pending.items())
    if kind == "full":
        _pending.clear()
    for key, changed in items:
        obj = _object(key)
        if obj is None:
            continue
        if kind == "preview" and changed & TOPOLOGY:
            continue  # a topology change waits for the full update
        _apply(obj, set(changed), preview=(kind == "preview"))
    if kind == "full" and not _pending:
        return None
    return 0.02


def flush():
    """Run every pending update now, in full. Returns {object name: Result (None when it failed)}."""
    out = {}
    items = list(_pending.items())
    _pending.clear()
    _debounce.pending = False
    for key, changed in items:
        obj = _object(key)
        if obj is not None:
            out[obj.name] = _apply(obj, set(changed), preview=False)
    return out


def pending():
    """{object name: set of changed parameter names} waiting for the timer."""
    out = {}
    for key, changed in _pending.items():
        obj = _object(key)
        out[obj.name if obj is not None else key] = set(changed)
    return out
