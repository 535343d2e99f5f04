"""Undo in a real Blender window (not background mode): run under a virtual X display by the ctest entry
blender_window_undo (native/tests/CMakeLists.txt):

    xvfb-run -a blender --factory-startup -P blender_tests/window/undo_in_a_window.py

Ctrl-Z (ed.undo) after a slider change, Add Perm Hair, Transfer Curls and a fit must give back the hair as it
was. The steps run from a timer inside the window's event loop (operators called with undo, as the UI calls
them); the script exits with 0 when every check passed, 1 otherwise, and prints one line per check.
"""
import os
import sys
import traceback

here = os.path.dirname(os.path.abspath(__file__))
repo = os.path.dirname(os.path.dirname(here))
for p in (os.environ.get("PERM_PYTHONPATH", os.path.join(repo, "build", "python")), os.path.join(repo, "addon")):
    if p not in sys.path:
        sys.path.insert(0, p)

import bpy  # noqa: E402
import numpy as np  # noqa: E402

import perm_hair  # noqa: E402

perm_hair.register()
failures = []


def check(ok, what):
    print("undo-window: %s %s" % ("ok  " if ok else "FAIL", what), flush=True)
    if not ok:
        failures.append(what)


def ctx():
    win = bpy.context.window_manager.windows[0]
    area = next(a for a in win.screen.areas if a.type == "VIEW_3D")
    return bpy.context.temp_override(window=win, area=area, region=area.regions[-1])


def op(fn, **kw):
    with ctx():
        return fn("EXEC_DEFAULT", True, **kw)  # True: push an undo step, as an operator run from the UI does


def undo():
    with ctx():
        return bpy.ops.ed.undo()


def push(message):
    with ctx():
        bpy.ops.ed.undo_push(message=message)


def hairs():
    from perm_hair import hair
    return sorted(o.name for o in bpy.data.objects if hair.is_perm_hair(o))


def positions(name):
    from perm_hair import curves
    return curves.get_positions(bpy.data.objects[name]).copy()


def steps():
    from perm_hair import hair, live
    with ctx():
        bpy.ops.object.select_all(action="SELECT")
        bpy.ops.object.delete()
    push("empty scene")
    yield 0.5
    # Add Perm Hair, then Ctrl-Z: the hair is gone.
    assert op(bpy.ops.perm.add_hair, roots=2000, points=16, seed_theta=3) == {"FINISHED"}
    yield 0.5
    a = hairs()[0]
    check(len(hairs()) == 1, "Add Perm Hair made a hair")
    undo()
    yield 0.5
    check(hairs() == [], "Ctrl-Z after Add Perm Hair removes it")
    assert op(bpy.ops.perm.add_hair, roots=2000, points=16, seed_theta=3) == {"FINISHED"}
    yield 0.5
    a = hairs()[0]
    # A slider change (the panel pushes an undo step for a property edit), then Ctrl-Z.
    before = positions(a)
    bpy.data.objects[a].perm_hair_settings.beta_sliders[0] = 2.0
    # the live timer applies it (preview, then the full update once the edits settle); on a loaded machine the
    # window's event loop can take seconds to get there, so wait for the full update rather than a fixed time
    for _ in range(240):
        yield 0.25
        if not live.pending() and np.abs(positions(a) - before).max() > 1e-4:
            break
    check(np.abs(positions(a) - before).max() > 1e-4, "the slider moved the hair")
    push("beta slider")
    undo()
    for _ in range(240):
        yield 0.25
        if not live.pending():
            break
    obj = bpy.data.objects[a]
    check(obj.perm_hair_settings.beta_sliders[0] == 0.0, "Ctrl-Z puts the slider back")
    check(np.abs(positions(a) - before).max() < 1e-6, "Ctrl-Z puts the hair back")
    check(hair.get_params(obj).beta_sliders[0] == 0.0, "Ctrl-Z puts the stored parameters back")
    # Transfer Curls from a second hair, then Ctrl-Z.
    assert op(bpy.ops.perm.add_hair, roots=2000, points=16, seed_theta=8, seed_beta=9) == {"FINISHED"}
    yield 0.5
    b = [n for n in hairs() if n != a][0]
    th_a, be_a, _ = hair.get_latents(bpy.data.objects[a])
    with ctx():
        for o in bpy.context.view_layer.objects:
            o.select_set(o.name in (a, b))
        bpy.context.view_layer.objects.active = bpy.data.objects[a]
    before = positions(a)
    assert op(bpy.ops.perm.transfer_curls) == {"FINISHED"}
    yield 0.5
    check(not np.array_equal(hair.get_latents(bpy.data.objects[a])[1], be_a), "Transfer Curls changed β")
    undo()
    yield 0.5
    th2, be2, _ = hair.get_latents(bpy.data.objects[a])
    check(np.array_equal(be2, be_a) and np.array_equal(th2, th_a), "Ctrl-Z after Transfer Curls gives β back")
    check(np.abs(positions(a) - before).max() < 1e-6, "Ctrl-Z after Transfer Curls gives the hair back")
    # Fit to Curves (a new fitted object), then Ctrl-Z.
    baked = hair.bake(bpy.data.objects[b])
    push("bake")
    with ctx():
        for o in bpy.context.view_layer.objects:
            o.select_set(o == baked)
        bpy.context.view_layer.objects.active = baked
    n = len(bpy.data.objects)
    assert op(bpy.ops.perm.fit_curves, synchronous=True, warmup_steps=2, steps=3, roots_per_step=300) == {"FINISHED"}
    yield 0.5
    check(len(bpy.data.objects) == n + 1, "Fit to Curves made a fitted hair")
    undo()
    yield 0.5
    check(len(bpy.data.objects) == n, "Ctrl-Z after Fit to Curves removes the fitted hair")


_it = [None]


def tick():
    try:
        if _it[0] is None:
            _it[0] = steps()
        return next(_it[0])
    except StopIteration:
        print("undo-window: %d failures" % len(failures), flush=True)
        os._exit(1 if failures else 0)
    except Exception:
        traceback.print_exc()
        print("undo-window: the steps raised", flush=True)
        os._exit(1)


bpy.app.timers.register(tick, first_interval=1.0)
