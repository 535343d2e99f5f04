"""Finding and importing the native module ``perm`` (bpy-free).

The add-on never lets an ImportError escape: ``load()`` returns the module or None, and ``status()`` holds
one sentence saying why it is missing (not found, built for another CPython, missing symbols) that the
preferences and the panel show verbatim.

Search order: an already importable ``perm``; the folder in ``PERM_PYTHONPATH``; the add-on preference
path (``set_extra_path``); ``<add-on>/native`` (a copy shipped in the zip); the repository's ``build/python``
when the add-on runs from a checkout. When PERM_PYTHONPATH is set, only it is searched. In Blender 4.2+ extensions the wheel puts ``perm`` on sys.path.
"""
import glob
import importlib
import os
import sys

_state = {"module": None, "message": "not loaded yet", "extra": None, "tried": False}

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # addon/perm_hair
REPO = os.path.dirname(os.path.dirname(HERE))  # the checkout root when run from addon/perm_hair

# What the add-on needs from perm (dotted: a name in an area submodule): a module without these is reported as
# unusable.
REQUIRED = ("Strands", "Head", "Model", "io.write_hair", "hair.resample", "system_info", "io.write_file_atomic")


def _has(mod, dotted):
    for part in dotted.split("."):
        if not hasattr(mod, part):
            return False
        mod = getattr(mod, part)
    return True


def _abi_tag():
    return "cpython-%d%d" % sys.version_info[:2]


def candidate_paths():
    """Folders to look for the perm package in. An explicit PERM_PYTHONPATH is the only one (no fallback
    to another build behind the user's back)."""
    if os.environ.get("PERM_PYTHONPATH"):
        return [os.environ["PERM_PYTHONPATH"]]
    paths = []
    for p in (_state["extra"], os.path.join(HERE, "native"), os.path.join(REPO, "build", "python")):
        if p and p not in paths:
            paths.append(p)
    return paths


def _explain(path, err):
    """One sentence for a failed import of perm found under `path`."""
    sos = glob.glob(os.path.join(path, "perm", "_perm*.so")) + glob.glob(os.path.join(path, "perm", "_perm*.pyd"))
    # '_perm.cpython-313-x86_64-linux-gnu.so' -> 'cpython-313'; only a different Python is an ABI mismatch.
    tags = sorted({"-".join(os.path.basename(s).split(".")[1].split("-")[:2]) for s in sos
                   if os.path.basename(s).count(".") >= 2})
    if sos and _abi_tag() not in tags:
        return ("The Perm native module in %s is built for %s, but this Blender runs Python %d.%d (%s): "
                "rebuild it with this Python (see docs/ADDON.md)." % (path, ", ".join(tags) or "another Python",
                                                                    sys.version_info[0], sys.version_info[1], _abi_tag()))
    return "The Perm native module in %s could not be loaded (%s: %s)." % (path, type(err).__name__, err)


def set_extra_path(path):
    """The add-on preference 'native module folder' (the folder holding the perm package)."""
    _state["extra"] = path or None
    if _state["module"] is None:
        _state["tried"] = False


def load(force=False):
    """The perm module, or None (then status() says why). Never raises."""
    if _state["module"] is not None:
        return _state["module"]
    if _state["tried"] and not force:
        return None
    _state["tried"] = True
    first_error = None
    paths = [None] + candidate_paths()
    for path in paths:
        added = False
        if path is not None:
            if not os.path.isdir(os.path.join(path, "perm")):
                continue
            if path not in sys.path:
                sys.path.insert(0, path)
                added = True
        try:
            for name in [n for n in sys.modules if n == "perm" or n.startswith("perm.")]:
                if sys.modules[name] is None:
                    del sys.modules[name]
            mod = importlib.import_module("perm")
            missing = [n for n in REQUIRED if not _has(mod, n)]
            if missing:
                raise ImportError("it lacks %s" % ", ".join(missing))
            _state["module"] = mod
            _state["message"] = ""
            return mod
        except Exception as err:  # ImportError, OSError (missing .so deps), ABI errors: all become a message
            for name in [n for n in sys.modules if n == "perm" or n.startswith("perm.")]:
                del sys.modules[name]
            if added:
                sys.path.remove(path)
            if first_error is None or (path is not None and first_error[0] is None):
                first_error = (path, err)
    if first_error is not None and first_error[0] is not None:
        _state["message"] = _explain(*first_error)
    else:
        _state["message"] = ("The Perm native module (perm) was not found. Looked in: %s. Install the add-on from "
                             "the zip that addon/tools/package.py builds (it carries the module), or build it "
                             "(bash native/scripts/build.sh --lean) and set its folder in the add-on preferences."
                             % ", ".join(candidate_paths()))
    return None


def load_submodule(name):
    """A pure-Python part of the perm package beside the native module (e.g. "params"); RuntimeError saying why
    when the module did not load or this build lacks it."""
    perm = load()
    if perm is None:
        raise RuntimeError(status())
    import importlib
    try:
        return importlib.import_module(perm.__name__ + "." + name)
    except ImportError as err:
        raise RuntimeError("this build of the perm module has no perm.%s (%s)" % (name, err)) from None


def status():
    """'' when perm is loaded, else one sentence saying why not."""
    load()
    return _state["message"]


def available():
    return load() is not None


def require():
    """The perm module, or RuntimeError saying why it did not load (status())."""
    perm = load()
    if perm is None:
        raise RuntimeError(status())
    return perm


def reset_for_tests(module=None, message="not loaded yet"):
    """Forget the loaded module (tests simulate a missing one with module=None)."""
    _state.update(module=module, message=message, tried=module is None and message != "not loaded yet")
