"""perm.codec: The frequency-domain PCA strand codec (native/src/codec).

Its names and the native ones they stand for: perm/_areas.py."""
from ._areas import export as _export

_export("codec", globals())
