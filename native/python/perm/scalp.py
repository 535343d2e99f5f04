"""perm.scalp: Heads: ours and the user's, the scalp's spherical map and texel grid (native/src/scalp, native/src/register).

The same objects as the flat names of perm (see perm/_areas.py for the mapping)."""
from ._areas import export as _export

_export("scalp", globals())
