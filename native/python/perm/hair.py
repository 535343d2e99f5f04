"""perm.hair: Strands as flat buffers and what is measured on them (native/src/hair).

Its names and the native ones they stand for: perm/_areas.py."""
from ._areas import export as _export

_export("hair", globals())
