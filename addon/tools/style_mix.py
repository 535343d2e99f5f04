"""Interpolation between two groom-engine styles (the engine's own interpolation sheet, contact_sheet.py
--kind grooms_interp): the engine has no latent space, so its styles are mixed parameter by parameter.

    mix_styles(a, b, t, part)  ->  style JSON text

a, b: style JSON texts (perm.groom.sample_style); t in [0, 1]; part: "global" (the haircut: lengths, parting,
lift, ...) or "local" (the curls: type, radius, period, frizz, clumps). Numbers of that part are interpolated
linearly; names and whole-number choices (parting, curl_type) are a's below t = 0.5 and b's from it. The other
part, the family name and the seed stay a's, so t = 0 is a itself and row "global" at t = 1 is b's haircut with
a's curls.
"""
import json

PARTS = ("global", "local")


def _mix_value(x, y, t):
    if isinstance(x, bool) or isinstance(y, bool) or isinstance(x, int) and isinstance(y, int):
        return x if t < 0.5 else y  # a choice (curl_type), not a quantity
    if isinstance(x, (int, float)) and isinstance(y, (int, float)):
        return (1.0 - t) * float(x) + t * float(y)
    return x if t < 0.5 else y  # names (parting)


def mix_styles(a, b, t, part):
    """Style JSON text between a and b (see the module docstring); ValueError names a bad argument."""
    if part not in PARTS:
        raise ValueError("mix_styles: part must be one of %s (got %r)" % (", ".join(PARTS), part))
    t = float(t)
    if not 0.0 <= t <= 1.0:
        raise ValueError("mix_styles: t must be in [0, 1] (got %g)" % t)
    sa, sb = json.loads(a), json.loads(b)
    for s, name in ((sa, "a"), (sb, "b")):
        if not isinstance(s.get(part), dict):
            raise ValueError("mix_styles: style %s has no '%s' parameters" % (name, part))
    pa, pb = sa[part], sb[part]
    if set(pa) != set(pb):
        raise ValueError("mix_styles: the styles' '%s' parameters differ: %s" % (part, sorted(set(pa) ^ set(pb))))
    sa[part] = {k: _mix_value(pa[k], pb[k], t) for k in pa}
    return json.dumps(sa)
