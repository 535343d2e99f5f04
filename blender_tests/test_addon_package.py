"""The packaged add-on installs and works without the checkout: a legacy zip built by addon/tools/package.py,
installed with Blender's own add-on installer into an empty user-scripts folder, in a fresh Blender whose
Python path does not reach build/ or assets/ (the zip carries the native module, our head and the model)."""
import os
import pathlib
import subprocess
import sys
import zipfile

import bpy
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]

CHILD = r"""
import sys, addon_utils, bpy
zip_path = sys.argv[sys.argv.index("--") + 1]
bpy.ops.preferences.addon_install(filepath=zip_path)
mod = addon_utils.enable("perm_hair", default_set=True)
assert mod is not None, "perm_hair did not enable"
from perm_hair import api
from perm_hair.core import model, native
assert native.load() is not None, native.status()
print("NATIVE", native.load().__file__)
print("HEAD", model.head_dir())
print("MODEL", model.default_model_path() or "<random compact>")
obj = api.generate(roots=1000, points=8)
print("STRANDS", len(obj.data.curves), "SURFACE", obj.data.surface.name)
"""


def _python_for_package():
    # package.py only needs the standard library; Blender's own interpreter may not be runnable as a script
    # host, so use the system Python (Debian's /usr/bin/python3, also inside the Blender 4.3 chroot).
    return "/usr/bin/python3" if os.path.exists("/usr/bin/python3") else sys.executable


def test_legacy_zip_installs_and_grows_hair_without_the_checkout(tmp_path):
    native_dir = os.environ.get("PERM_PYTHONPATH", str(REPO / "build" / "python"))
    dist = tmp_path / "dist"
    subprocess.run([_python_for_package(), str(REPO / "addon" / "tools" / "package.py"), "--native", native_dir,
                    "--out", str(dist)], check=True, capture_output=True, text=True, timeout=300)
    zips = list(dist.glob("perm_hair-*-legacy.zip"))
    assert len(zips) == 1
    names = zipfile.ZipFile(zips[0]).namelist()
    assert "perm_hair/assets/head/head.obj" in names and "perm_hair/__init__.py" in names
    assert any(n.startswith("perm_hair/native/perm/_perm") for n in names)
    shipped = (REPO / "assets" / "models" / "perm_compact.safetensors").is_file()
    assert ("perm_hair/models/perm_compact.safetensors" in names) == shipped

    scripts = tmp_path / "user_scripts"
    scripts.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PERM_PYTHONPATH", "PERM_ASSETS_DIR")}
    env["BLENDER_USER_SCRIPTS"] = str(scripts)
    child = tmp_path / "child.py"
    child.write_text(CHILD)
    r = subprocess.run([bpy.app.binary_path, "-b", "--factory-startup", "--python-exit-code", "1", "-P", str(child),
                        "--", str(zips[0])], env=env, capture_output=True, text=True,
                       timeout=600, cwd=str(tmp_path))
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-3000:]
    lines = {l.split(" ", 1)[0]: l.split(" ", 1)[1] for l in out.splitlines()
             if l.split(" ", 1)[0] in ("NATIVE", "HEAD", "MODEL", "STRANDS")}
    installed = str(scripts)
    # Everything came from the installed copy, nothing from the checkout.
    assert lines["NATIVE"].startswith(installed), lines
    assert lines["HEAD"].startswith(installed), lines
    if shipped:
        assert lines["MODEL"].startswith(installed), lines
    assert lines["STRANDS"].split()[0] == "1000", lines
