"""A screenshot of the Perm panel in a real Blender window (needs a display; Xvfb works):

    xvfb-run -s "-screen 0 1600x1000x24" blender --factory-startup -P addon/tools/screenshot_panel.py -- \
        --out docs/images/addon_panel.png [--roots 10000]

Adds Perm hair on our head, opens the sidebar's Perm tab, frames the head, waits for the window to draw,
saves the screenshot and quits.
"""
import os
import sys

here = os.path.dirname(os.path.abspath(__file__))
repo = os.path.dirname(os.path.dirname(here))
for p in (os.environ.get("PERM_PYTHONPATH", os.path.join(repo, "build", "python")), os.path.join(repo, "addon")):
    if p not in sys.path:
        sys.path.insert(0, p)

import bpy  # noqa: E402

argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
out = os.path.abspath(argv[argv.index("--out") + 1]) if "--out" in argv else os.path.join(repo, "docs", "images", "addon_panel.png")
roots = int(argv[argv.index("--roots") + 1]) if "--roots" in argv else 10000


def setup():
    import perm_hair
    perm_hair.register()
    from perm_hair import api
    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o)
    obj = api.generate(seed_theta=11, seed_beta=3, roots=roots, points=32)
    api.set_params(obj, theta_sliders=[0.6, -0.4], beta_sliders=[0.8])
    for o in bpy.context.view_layer.objects:
        o.select_set(o is obj)
    bpy.context.view_layer.objects.active = obj
    for area in bpy.context.screen.areas:
        if area.type == "VIEW_3D":
            space = area.spaces.active
            space.show_region_ui = True
            space.shading.type = "SOLID"
            space.overlay.show_floor = False
            r3d = space.region_3d
            r3d.view_perspective = "PERSP"
            from mathutils import Euler, Vector
            r3d.view_rotation = Euler((1.35, 0.0, -0.55)).to_quaternion()
            r3d.view_location = Vector((0.0, 0.0, 0.02))
            r3d.view_distance = 0.75
            for region in area.regions:
                if region.type == "UI":
                    try:
                        region.active_panel_category = "Perm"
                    except (AttributeError, TypeError):
                        pass
    return 2.0


def shoot():
    os.makedirs(os.path.dirname(out), exist_ok=True)
    win = bpy.context.window_manager.windows[0]
    area = next(a for a in win.screen.areas if a.type == "VIEW_3D")
    with bpy.context.temp_override(window=win, area=area) if hasattr(bpy.context, "temp_override") else _nullctx():
        bpy.ops.screen.screenshot(filepath=out)
    print("screenshot:", out)
    bpy.ops.wm.quit_blender()


class _nullctx:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


bpy.app.timers.register(setup, first_interval=1.0)
bpy.app.timers.register(shoot, first_interval=6.0)
