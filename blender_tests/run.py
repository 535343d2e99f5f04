"""Runs the headless-Blender test suite with pytest inside Blender's own Python.

    blender -b --factory-startup --python-exit-code 1 -P blender_tests/run.py -- [pytest args]

Environment: PERM_PYTHONPATH = the build's python folder (holding the `perm` module), PERM_ASSETS_DIR.
Exit status = pytest's (non-zero on failure or when no test was collected).
"""
import os
import sys

here = os.path.dirname(os.path.abspath(__file__))
repo = os.path.dirname(here)
for path in (os.environ.get("PERM_PYTHONPATH", os.path.join(repo, "build", "python")), os.path.join(repo, "addon")):
    if path not in sys.path:
        sys.path.insert(0, path)

import pytest  # noqa: E402  (Debian's python3-pytest; Blender uses the system Python)

args = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
code = pytest.main(["-q", "-p", "no:cacheprovider", here, *args])
sys.exit(int(code))
