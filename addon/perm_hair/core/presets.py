"""Hairstyle presets (bpy-free): a hair's θ, β and look settings under a name, applied to any other hair.

A preset is a Perm parameter file (perm.params, ours: .json) without roots, whose ``preset`` entry names it and
holds the settings that make its look (points, radius, smoothing) and, as a suggestion only, its density: an
applied preset sets the target's base latents (origin "preset") and look settings and keeps the target's own
roots (they belong to its head). Two folders:
  the user's   ``$XDG_CONFIG_HOME/perm_hair/presets`` (or ``~/.config/...``): Save Preset writes here
  shipped      ``presets/`` beside the add-on (``assets/presets`` in a checkout): made from the shipped
               model's samples by ``addon/tools/make_presets.py``; never overwritten (a user preset of the same
               name comes first).
A preset made with another model is refused when its latents do not fit the hair's model (the shapes differ)
and applied with a note when they fit but the model file differs (same configuration, other weights: another
hairstyle).
"""
import os
import re

import numpy as np

from . import native

LOOK = ("points", "radius", "smooth_k")  # settings a preset carries (and roots, a suggestion)
NAME = re.compile(r"^[\w][\w .,()+-]{0,63}$")


def user_dir():
    base = os.environ.get("XDG_CONFIG_HOME") or os.path.join(os.path.expanduser("~"), ".config")
    return os.path.join(base, "perm_hair", "presets")


def shipped_dir():
    for d in (os.path.join(native.HERE, "presets"), os.path.join(native.REPO, "assets", "presets")):
        if os.path.isdir(d):
            return d
    return None


def _file_name(name):
    return re.sub(r"[^\w.-]+", "_", name.strip()).strip("._") + ".json"


def check_name(name):
    name = (name or "").strip()
    if not NAME.match(name):
        raise ValueError("preset name %r: 1-64 letters, digits, spaces or . , ( ) + - _ (starting with a letter "
                         "or digit)" % name)
    return name


def list_presets():
    """[(name, path, shipped)], user presets first, then shipped ones not shadowed by a user preset of that
    name; sorted by name within each. Unreadable files are skipped (and said so on stdout)."""
    import json
    out, seen = [], set()
    for d, shipped in ((user_dir(), False), (shipped_dir(), True)):
        if not d or not os.path.isdir(d):
            continue
        found = []
        for f in sorted(os.listdir(d)):
            if not f.endswith(".json"):
                continue
            path = os.path.join(d, f)
            try:
                with open(path, encoding="utf-8") as fh:
                    name = json.load(fh)["preset"]["name"]
                if not isinstance(name, str):  # a list would break the set below, a number the sorting
                    raise TypeError("preset.name is a %s" % type(name).__name__)
            except (OSError, ValueError, KeyError, TypeError, RecursionError):  # RecursionError: nested too deep
                print("Perm Hair: %s is not a preset; skipped" % path)
                continue
            if name not in seen:
                found.append((name, path, shipped))
                seen.add(name)
        out += sorted(found)
    return out


def find(name):
    for n, path, shipped in list_presets():
        if n == name:
            return path, shipped
    raise KeyError("no preset named %r (in %s%s)" % (name, user_dir(),
                                                       " or %s" % shipped_dir() if shipped_dir() else ""))


def save(name, model, theta, beta, settings, model_path="", overwrite=False, directory=None, describe=None):
    """Write preset `name` (the user folder unless `directory`): θ, β W+ of `model`, `settings` (a dict with the
    LOOK keys and "roots"); `describe` (a dict) is kept beside it. Returns the path. ValueError for a bad name,
    FileExistsError for an existing preset without overwrite."""
    name = check_name(name)
    pp = native.load_submodule("params")
    d = directory or user_dir()
    path = os.path.join(d, _file_name(name))
    if os.path.exists(path) and not overwrite:
        raise FileExistsError("a preset named %r exists (%s): overwrite it or choose another name" % (name, path))
    p = pp.from_model(model, np.asarray(theta, np.float32), np.asarray(beta, np.float32), None, model_path=model_path)
    look = {k: settings[k] for k in LOOK + ("roots",) if k in settings}
    p.extra["preset"] = {"name": name, "settings": look}
    if describe:
        p.extra["preset"]["describe"] = dict(describe)
    os.makedirs(d, exist_ok=True)
    return pp.save(path, p, model)


def load(path, model, model_path=""):
    """(θ, β W+ float32, settings dict, note) of a preset file for `model`; ValueError naming the file when it
    is no preset or does not fit the model."""
    pp = native.load_submodule("params")
    p = pp.load(path, model)  # validated against the model's shapes
    info = p.extra.get("preset")
    if not isinstance(info, dict) or "name" not in info:
        raise ValueError("%s: not a preset (no 'preset' entry): import it as parameters instead" % path)
    settings = info.get("settings") or {}
    if not isinstance(settings, dict):
        raise ValueError("%s: preset.settings: expected an object" % path)
    theta, beta = pp.wplus(p, model)
    note = ""
    own = pp.model_identity(model, model_path)
    if p.model_id and p.model_id.get("sha256") and p.model_id.get("sha256") != own.get("sha256"):
        note = "preset %r was made with another model file (%s): the same latents give another hairstyle here" % (
            info["name"], os.path.basename(p.model) or p.model_id.get("config", "?"))
    return np.asarray(theta, np.float32), np.asarray(beta, np.float32), settings, note


def delete(name):
    path, shipped = find(name)
    if shipped:
        raise ValueError("preset %r is shipped with the add-on and cannot be deleted" % name)
    os.remove(path)
    return path
