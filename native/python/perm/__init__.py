"""Perm Hair: the native Perm hair model (He et al., ICLR 2025) on the CPU.

Everything heavy lives in the C++ extension ``perm._perm``; this package re-exports it and adds small
Python conveniences. Arrays are float32 and C-contiguous; frames and units are stated per function
(ours: metres, +Z up, face toward -Y).
"""
from ._perm import *  # noqa: F401,F403
from ._perm import __version__  # noqa: F401
from .model import Model, assets_dir, default_head, default_codec, default_model_path  # noqa: F401,E402
