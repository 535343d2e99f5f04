"""perm.fit: Cameras, the differentiable rasteriser, image conditions and point fits (native/src/fit).

The same objects as the flat names of perm (see perm/_areas.py for the mapping)."""
from ._areas import export as _export

_export("fit", globals())
