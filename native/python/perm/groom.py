"""perm.groom: Our procedural groom engine: styles, families, training and held-out seeds (native/src/groom).

Its names and the native ones they stand for: perm/_areas.py."""
from ._areas import export as _export

_export("groom", globals())
