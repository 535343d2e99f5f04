"""perm.io: Hair, root, texture and tensor files; frames; writes that never destroy the file they replace (native/src/io).

The same objects as the flat names of perm (see perm/_areas.py for the mapping)."""
from ._areas import export as _export

_export("io", globals())
