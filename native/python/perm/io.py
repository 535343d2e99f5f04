"""perm.io: Hair, root, texture and tensor files; frames; writes that never destroy the file they replace (native/src/io).

Its names and the native ones they stand for: perm/_areas.py."""
from ._areas import export as _export

_export("io", globals())
