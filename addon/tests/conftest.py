"""The bpy-free core of the add-on (addon/perm_hair/core), tested by pytest in Debian's Python, outside Blender
(ctest addon_core_pytest): PYTHONPATH = the build's python folder (the perm module) and addon/."""
import os
import sys

here = os.path.dirname(os.path.abspath(__file__))
addon = os.path.dirname(here)
repo = os.path.dirname(addon)
for p in (os.environ.get("PERM_PYTHONPATH", os.path.join(repo, "build", "python")), addon):
    if p not in sys.path:
        sys.path.insert(0, p)
