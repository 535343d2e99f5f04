"""perm.codec: The frequency-domain PCA strand codec (native/src/codec).

The same objects as the flat names of perm (see perm/_areas.py for the mapping)."""
from ._areas import export as _export

_export("codec", globals())
