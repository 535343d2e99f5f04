"""perm.train: Training pools, checkpoints, texture fitting and evaluation (native/src/train, native/src/texture).

The same objects as the flat names of perm (see perm/_areas.py for the mapping)."""
from ._areas import export as _export

_export("train", globals())
