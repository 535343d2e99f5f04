"""The heads hair grows on (bpy-free): ours, or a user's mesh registered onto ours (perm.UserHead).

A head gives roots on its scalp (its mesh's object space and units), where they sit on our head (the model's
template: what the model is evaluated at), and carries the template's strands back onto it. Our own head maps
to itself. User heads are cached in memory by key and on disk (``perm_hair/heads/<key>`` in the user's cache
folder, ``$XDG_CACHE_HOME`` or ``~/.cache``), the key being a SHA-256 of the mesh's vertices and triangles, so a
mesh is registered once and an edited mesh again.
"""
import hashlib
import os

import numpy as np

from . import native
from .model import head_dir

OURS = "ours"
_heads = {}


def cache_root():
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "perm_hair", "heads")


def mesh_key(vertices, faces, extra=b""):
    """A stable key of a triangle mesh (and whatever else decides its registration, e.g. a skin mask)."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(vertices, np.float32).tobytes())
    h.update(np.ascontiguousarray(faces, np.int32).tobytes())
    h.update(extra)
    return h.hexdigest()[:24]


def template():
    """Our head (perm.Head), the model's template."""
    return native.load().Head.load(head_dir()) if OURS not in _heads else _heads[OURS].head


class OurHead:
    key = OURS

    def __init__(self):
        self.head = native.load().Head.load(head_dir())
        self.text = "our head"

    def sample_roots(self, count, seed):
        pos, nrm = self.head.sample_roots(int(count), int(seed))[:2]
        return np.ascontiguousarray(pos, np.float32), np.ascontiguousarray(nrm, np.float32)

    def to_template(self, roots):
        return np.ascontiguousarray(roots, np.float32)

    def carry(self, pts, roots):
        return pts

    def to_head_frame(self, points):
        return points


class RegisteredHead:
    """A user's mesh registered onto our head (perm.UserHead)."""

    def __init__(self, key, user_head):
        self.key = key
        self.user = user_head
        self.text = user_head.registration["text"]
        self._template_roots = (None, None)

    def sample_roots(self, count, seed):
        pos, nrm = self.user.sample_roots(int(count), int(seed))
        return np.ascontiguousarray(pos, np.float32), np.ascontiguousarray(nrm, np.float32)

    def to_template(self, roots):
        roots = np.ascontiguousarray(roots, np.float32)
        cached_roots, cached = self._template_roots  # a slider drag keeps its roots: map them once
        if cached_roots is not None and cached_roots.shape == roots.shape and np.array_equal(cached_roots, roots):
            return cached
        t = np.ascontiguousarray(self.user.template_roots(roots), np.float32)
        self._template_roots = (roots.copy(), t)
        return t

    def carry(self, pts, roots):
        return self.user.carry_strands(pts, np.ascontiguousarray(roots, np.float32))

    def to_head_frame(self, points):
        """Template-frame points (N, 3) to the mesh's frame (no root correction, no push-out): guide strands."""
        return self.user.to_user_frame(np.ascontiguousarray(points, np.float32))


def ours():
    if OURS not in _heads:
        _heads[OURS] = OurHead()
    return _heads[OURS]


def get(key):
    """The head of a key: ours, or a user head registered earlier (memory or disk). KeyError when unknown."""
    if key in (None, "", OURS):
        return ours()
    if key in _heads:
        return _heads[key]
    d = os.path.join(cache_root(), key)
    perm = native.load()
    if not perm.UserHead.is_user_head_dir(d):
        raise KeyError(key)
    h = RegisteredHead(key, perm.UserHead.load(d, ours().head))
    _heads[key] = h
    return h


def _keys(vertices, faces, skin_faces, scalp_faces, up="auto", facing=None):
    vertices = np.ascontiguousarray(vertices, np.float32).reshape(-1, 3)
    faces = np.ascontiguousarray(faces, np.int32).reshape(-1, 3)
    skin = None if skin_faces is None else np.ascontiguousarray(skin_faces, np.uint8)
    extra = (b"" if skin is None else skin.tobytes()) + (b"" if up == "auto" else b"up=" + up.encode()) + \
        (b"" if facing is None else b"facing=" + np.asarray(facing, np.float32).tobytes())
    base = mesh_key(vertices, faces, extra)
    scalp = None if scalp_faces is None else np.ascontiguousarray(scalp_faces, np.uint8)
    key = base if scalp is None else base + "-" + hashlib.sha256(scalp.tobytes()).hexdigest()[:8]
    return vertices, faces, skin, scalp, base, key


def find(vertices, faces, skin_faces=None, scalp_faces=None, up="auto", facing=None):
    """The head of this mesh when it was registered before (memory or the disk cache), else None: no fitting."""
    try:
        return get(_keys(vertices, faces, skin_faces, scalp_faces, up, facing)[-1])
    except KeyError:
        return None


def register(vertices, faces, skin_faces=None, scalp_faces=None, progress=None, up="auto", facing=None):
    """The RegisteredHead of a mesh (vertices (V, 3), triangles (F, 3), object space): from the cache when this
    exact mesh was registered before, else fitted now and cached. skin_faces (F,): the faces that may be the
    head's skin; scalp_faces (F,): where hair grows, overriding the scalp found (cached as its own key); up:
    "z" | "y" (the mesh's up axis, e.g. the scene's up in its object space) or "auto" (both tried); facing (3,):
    where the face looks in the mesh's frame (preferred among orientations that fit nearly as well) or None.
    ValueError names what is wrong."""
    perm = native.load()
    vertices, faces, skin, scalp, base, key = _keys(vertices, faces, skin_faces, scalp_faces, up, facing)
    try:
        return get(key)
    except KeyError:
        pass
    base_dir = os.path.join(cache_root(), base)
    if perm.UserHead.is_user_head_dir(base_dir):
        user = perm.UserHead.load(base_dir, ours().head)
    else:
        user = perm.UserHead.fit(vertices, faces, ours().head, up=up, skin_faces=skin, facing=facing,
                                 progress=progress)
        _save(user, base_dir)
    if scalp is not None:
        user.set_scalp_faces(scalp)
        _save(user, os.path.join(cache_root(), key))
    h = RegisteredHead(key, user)
    _heads[key] = h
    return h


def _save(user, d):
    try:
        user.save(d)
    except (OSError, RuntimeError, ValueError) as err:  # a read-only cache only costs the next session a refit
        print("Perm Hair: could not cache the head registration in %s: %s" % (d, err))
