"""perm.train: Training pools, checkpoints, texture fitting and evaluation (native/src/train, native/src/texture).

Its names and the native ones they stand for: perm/_areas.py."""
from ._areas import export as _export

_export("train", globals())
