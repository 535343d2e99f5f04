"""perm.scalp: Heads: ours and the user's, the scalp's spherical map and texel grid (native/src/scalp, native/src/register).

Its names and the native ones they stand for: perm/_areas.py."""
from ._areas import export as _export

_export("scalp", globals())
