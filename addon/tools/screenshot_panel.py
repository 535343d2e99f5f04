"""A screenshot of the Perm panel in a real Blender window (needs a display; Xvfb works). Two steps, so
that Blender opens a file (no splash screen):

    blender -b --factory-startup -P addon/tools/screenshot_panel.py -- --make-scene /tmp/panel.blend [--roots N]
    xvfb-run -s "-screen 0 1600x1000x24" blender --factory-startup /tmp/panel.blend \
        -P addon/tools/screenshot_panel.py -- --out docs/images/addon_panel.png

The second opens the sidebar's Perm tab (4.x: Region.active_panel_category; 3.4 cannot select a tab from
Python, so there the panel is shown atop the Item tab), frames the head, waits for the window to draw, saves the screenshot and quits.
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


def make_scene(path):
    import perm_hair
    perm_hair.register()
    from perm_hair import api
    bpy.ops.wm.read_factory_settings(use_empty=True)
    obj = api.generate(seed_theta=11, seed_beta=3, roots=roots, points=32)
    api.set_params(obj, theta_sliders=[0.6, -0.4], beta_sliders=[0.8])
    for o in bpy.context.view_layer.objects:
        o.select_set(o is obj)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath(path))
    print("scene:", path)


def setup():
    import perm_hair
    perm_hair.register()
    from perm_hair import hair, ui
    if "active_panel_category" not in bpy.types.Region.bl_rna.properties.keys():
        # 3.4 cannot switch the sidebar to the Perm tab from Python: show the panel atop the open tab.
        bpy.utils.unregister_class(ui.PERM_PT_hair)
        ui.PERM_PT_hair.bl_category = "Item"
        ui.PERM_PT_hair.bl_order = -1
        bpy.utils.register_class(ui.PERM_PT_hair)
    obj = next(o for o in bpy.data.objects if hair.is_perm_hair(o))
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
    return None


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


if "--make-scene" in argv:
    make_scene(argv[argv.index("--make-scene") + 1])
else:
    bpy.app.timers.register(setup, first_interval=1.0)
    bpy.app.timers.register(shoot, first_interval=8.0)
