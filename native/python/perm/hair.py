"""perm.hair: Strands as flat buffers and what is measured on them (native/src/hair).

The same objects as the flat names of perm (see perm/_areas.py for the mapping)."""
from ._areas import export as _export

_export("hair", globals())
