"""Perm Hair: the native Perm hair model (He et al., ICLR 2025) on the CPU.

Everything heavy lives in the C++ extension ``perm._perm``; this package re-exports it and adds small
Python conveniences. Arrays are float32 and C-contiguous; frames and units are stated per function
(ours: metres, +Z up, face toward -Y).
"""
import os as _os

# OpenMP threads that wait passively: inside Blender (its own threads) and on shared machines, spinning
# barriers of preempted threads cost 10x on small models; idle speed is the same. libgomp reads this when
# the extension loads, so it must be set before the import below (an explicit setting wins).
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from ._perm import *  # noqa: F401,F403,E402
from ._perm import __version__  # noqa: F401
from .model import Model, assets_dir, default_head, default_codec, default_model_path  # noqa: F401,E402
