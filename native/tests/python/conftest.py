"""Shared pytest fixtures: the module under test is the build's `perm` (PYTHONPATH set by ctest)."""
import os
import pathlib

import pytest

REPO = pathlib.Path(__file__).resolve().parents[3]


@pytest.fixture(scope="session")
def assets_dir():
    return pathlib.Path(os.environ.get("PERM_ASSETS_DIR", REPO / "assets"))


@pytest.fixture(scope="session")
def perm_cli():
    path = os.environ.get("PERM_CLI", str(REPO / "build" / "bin" / "perm"))
    if not os.path.exists(path):
        pytest.fail(f"perm CLI not found at {path}; build first")
    return path
