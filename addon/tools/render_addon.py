"""A Cycles render of Perm hair on our head through the add-on's headless API:

    blender -b --factory-startup -P addon/tools/render_addon.py -- --out docs/images/addon_render.png \
        [--roots 30000] [--samples 32] [--size 640] [--seed 11]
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


def arg(name, default, cast=str):
    return cast(argv[argv.index(name) + 1]) if name in argv else default


out = os.path.abspath(arg("--out", os.path.join(repo, "docs", "images", "addon_render.png")))
bpy.ops.wm.read_factory_settings(use_empty=True)
import perm_hair  # noqa: E402
perm_hair.register()
from perm_hair import api  # noqa: E402

seed = arg("--seed", 11, int)
obj = api.generate(seed_theta=seed, seed_beta=seed, roots=arg("--roots", 30000, int), points=32, radius=0.00012)
head = obj.parent
skin = bpy.data.materials.new("skin")
skin.use_nodes = True
bsdf = skin.node_tree.nodes.get("Principled BSDF")
if bsdf is not None:
    bsdf.inputs["Base Color"].default_value = (0.8, 0.6, 0.5, 1.0)
head.data.materials.append(skin)
os.makedirs(os.path.dirname(out), exist_ok=True)
api.render(out, samples=arg("--samples", 32, int), size=arg("--size", 640, int))
print("render:", out)
