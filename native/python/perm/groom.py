"""perm.groom: Our procedural groom engine: styles, families, training and held-out seeds (native/src/groom).

The same objects as the flat names of perm (see perm/_areas.py for the mapping)."""
from ._areas import export as _export

_export("groom", globals())
