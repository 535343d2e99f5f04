"""Fixtures for tests that run inside headless Blender (see run.py)."""
import os
import pathlib

import bpy
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def empty_scene():
    """Every test starts from an empty factory scene."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    yield


@pytest.fixture(scope="session")
def assets_dir():
    return pathlib.Path(os.environ.get("PERM_ASSETS_DIR", REPO / "assets"))


@pytest.fixture(scope="session")
def addon():
    """The perm_hair add-on, registered once for the session (classes survive factory resets)."""
    import perm_hair
    if not hasattr(bpy.types.Object, "perm_hair_settings"):
        perm_hair.register()
    return perm_hair


@pytest.fixture()
def tmp_dir(tmp_path):
    return tmp_path
