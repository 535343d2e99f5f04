"""perm.fit: Cameras, the differentiable rasteriser, image conditions and point fits (native/src/fit).

Its names and the native ones they stand for: perm/_areas.py."""
from ._areas import export as _export

_export("fit", globals())
