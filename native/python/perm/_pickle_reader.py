"""Reads EG3D-style network pickles (the official Perm checkpoints) without torch and without running them.

The official pickles hold ``torch_utils.persistence`` objects whose ``meta`` carries the *source code* of
their defining module; the official loader executes it. This reader never imports or executes anything
named by the pickle: ``find_class`` maps

- ``torch_utils.persistence._reconstruct_persistent_obj`` to :class:`PersistentObject` (keeps ``meta``:
  ``class_name``, ``module_src`` for auditing, ``state`` = the module's ``__dict__``);
- torch's tensor rebuild functions (``torch._utils._rebuild_tensor_v2``, ``_rebuild_parameter``,
  ``_rebuild_parameter_with_state``, ``torch._tensor._rebuild_from_type_v2``) to numpy equivalents, and
  ``torch.storage._load_from_bytes`` to a reader of the embedded ``torch.save`` blob (legacy format or zip);
- a few harmless builtins (``collections.OrderedDict``, ``set``, ...) and numpy's own reconstructors to
  themselves;
- every other class (``StrandCodec``, ``dnnlib.util.EasyDict``, torch.nn built-ins, ...) to a generic
  :class:`Stub` that accepts any state.

Tensors come back as numpy arrays (C-contiguous; float tensors keep their dtype, bfloat16 becomes float32).
Every defect raises :class:`PickleFormatError` (a ValueError) naming the source file.

Legacy ``torch.save`` blob layout (what ``_load_from_bytes`` receives from ``TypedStorage.__reduce__``):
pickle(magic 0x1950a86a20f9469cfc6c), pickle(protocol 1001), pickle(sys_info dict), pickle(object) whose
persistent ids are ``('storage', StorageType, key, location, numel, view_metadata)``, pickle(sorted list of
keys), then per key: int64 LE element count + the raw little-endian elements.
Zip layout: ``<dir>/data.pkl`` with persistent ids ``('storage', StorageType, key, location, numel)`` and the
raw bytes of storage ``key`` in ``<dir>/data/<key>``.
"""
from __future__ import annotations

import collections
import io
import pickle
import struct
import zipfile

import numpy as np

LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
LEGACY_PROTOCOL = 1001

# torch storage class name -> numpy dtype of its elements ("bf16" handled specially).
_STORAGE_DTYPES = {
    "FloatStorage": np.dtype("<f4"),
    "DoubleStorage": np.dtype("<f8"),
    "HalfStorage": np.dtype("<f2"),
    "BFloat16Storage": "bf16",
    "LongStorage": np.dtype("<i8"),
    "IntStorage": np.dtype("<i4"),
    "ShortStorage": np.dtype("<i2"),
    "CharStorage": np.dtype("i1"),
    "ByteStorage": np.dtype("u1"),
    "BoolStorage": np.dtype("?"),
    "UntypedStorage": np.dtype("u1"),
}
# torch dtype attribute name (torch.float32 pickles as the global torch.float32) -> numpy dtype.
_TORCH_DTYPES = {
    "float32": "<f4", "float": "<f4", "float64": "<f8", "double": "<f8", "float16": "<f2", "half": "<f2",
    "bfloat16": "<f4", "int64": "<i8", "long": "<i8", "int32": "<i4", "int": "<i4", "int16": "<i2",
    "short": "<i2", "int8": "i1", "uint8": "u1", "bool": "?",
}


MAX_EXPANDED_ELEMENTS = 1 << 22  # an overlapping (stride-0) tensor view is materialised up to this size
MAX_PLAIN_DEPTH = 64  # nesting of the kwargs _init_kwargs walks
MAX_PLAIN_NODES = 1 << 20  # values visited there (a list reused 40 levels deep is a 2^40-node tree)


class PickleFormatError(ValueError):
    """A network pickle (or a torch blob inside it) is truncated, corrupt or not what was expected."""


class PersistentObject:
    """What ``_reconstruct_persistent_obj(meta)`` stands for: a persistent class instance, never executed.

    ``class_name``: the class name; ``module_src``: the embedded source (kept for auditing, never run);
    ``state``: the instance ``__dict__`` (``_parameters``, ``_buffers``, ``_modules``, ``_init_kwargs``, ...).
    """

    def __init__(self, meta):
        if not isinstance(meta, dict):
            raise PickleFormatError(f"_reconstruct_persistent_obj: meta is a {type(meta).__name__}, expected a dict")
        state = meta.get("state")
        if state is None:
            state = {}
        if not isinstance(state, dict):
            raise PickleFormatError(
                f"_reconstruct_persistent_obj: meta['state'] of class {meta.get('class_name')!r} is a "
                f"{type(state).__name__}, expected a dict")
        self.meta = meta
        self.class_name = str(meta.get("class_name", "?"))
        self.module_src = meta.get("module_src", "")
        self.version = meta.get("version")
        self.state = dict(state)

    def __repr__(self):
        return f"<persistent {self.class_name}>"


class Stub(dict):
    """Generic stand-in for any class the pickle names (subclassed per name by :func:`_stub_class`).

    A dict so that dict subclasses (EasyDict, OrderedDict-like) receive their items; ``state`` holds what
    ``__setstate__`` / BUILD gave (the instance ``__dict__`` for nn.Module classes); ``args`` the
    constructor arguments; ``items`` what list-style APPENDS gave.
    """

    stub_module = ""
    stub_name = ""

    def __new__(cls, *args, **kwargs):
        obj = super().__new__(cls)
        object.__setattr__(obj, "state", {})
        object.__setattr__(obj, "args", args)
        object.__setattr__(obj, "items_list", [])
        return obj

    def __init__(self, *args, **kwargs):  # never run dict.__init__ with foreign arguments
        object.__setattr__(self, "args", args)

    def __setstate__(self, state):
        if isinstance(state, tuple) and len(state) == 2:  # (dict state, slot state)
            for part in state:
                if isinstance(part, dict):
                    self.state.update(part)
            return
        if isinstance(state, dict):
            self.state.update(state)
        else:
            object.__setattr__(self, "state", {"__state__": state})

    def append(self, item):
        self.items_list.append(item)

    def extend(self, items):
        self.items_list.extend(items)

    def __setattr__(self, name, value):  # pickle's BUILD falls back to setattr for slot state
        self.state[name] = value

    def __repr__(self):
        return f"<stub {self.stub_module}.{self.stub_name}>"

    __hash__ = object.__hash__  # usable as a set member / dict key like the original objects


_STUB_CLASSES: dict = {}


def _stub_class(module: str, name: str):
    key = (module, name)
    cls = _STUB_CLASSES.get(key)
    if cls is None:
        cls = type(name.split(".")[-1] or "Stub", (Stub,), {"stub_module": module, "stub_name": name})
        _STUB_CLASSES[key] = cls
    return cls


class StorageType:
    """Stand-in for ``torch.FloatStorage`` & co.: only the element dtype matters."""

    def __init__(self, name: str):
        self.name = name
        self.dtype = _STORAGE_DTYPES[name]

    def __repr__(self):
        return f"<torch.{self.name}>"


class TorchDtype:
    """Stand-in for ``torch.float32`` & co. (they may appear as attributes of modules)."""

    def __init__(self, name: str):
        self.name = name
        self.numpy = np.dtype(_TORCH_DTYPES[name])

    def __repr__(self):
        return f"<torch.{self.name}>"


class Storage:
    """A flat torch storage: ``array`` (1-D numpy) once read; ``dtype`` its element type."""

    def __init__(self, dtype, numel: int, key: str, location: str):
        self.dtype = dtype
        self.numel = numel
        self.key = key
        self.location = location
        self.array = None


def _torch_device(*args):
    return str(args[0]) if args else "cpu"


def _torch_size(*args):
    return tuple(args[0]) if args else ()


def _codecs_encode(text, encoding="utf-8", *rest):
    # protocol-2 pickles write bytes as _codecs.encode(str, 'latin1')
    if not isinstance(text, str) or str(encoding).lower().replace("-", "") not in ("latin1", "utf8"):
        raise PickleFormatError(f"_codecs.encode with {type(text).__name__}/{encoding!r} is not allowed")
    return text.encode(encoding)


def _copyreg_reconstructor(cls, base, state):
    # protocol 0/1 object pickling; only our stubs and plain containers are constructible
    if isinstance(cls, type) and issubclass(cls, Stub):
        obj = cls()
        if isinstance(state, dict):
            obj.update(state)
        return obj
    if cls in (dict, list, set, collections.OrderedDict, object) and base in (object, cls):
        return cls() if state is None else cls(state)
    raise PickleFormatError(f"copyreg._reconstructor of {cls!r} is not allowed")


def _copyreg_newobj(cls, *args):
    if isinstance(cls, type) and (issubclass(cls, Stub) or cls in (dict, list, set, collections.OrderedDict,
                                                                      object)):
        return cls.__new__(cls, *args)
    raise PickleFormatError(f"copyreg.__newobj__ of {cls!r} is not allowed")


_SAFE_BUILTINS = {
    "set": set, "frozenset": frozenset, "dict": dict, "list": list, "tuple": tuple, "slice": slice,
    "complex": complex, "bytearray": bytearray, "bytes": bytes, "int": int, "float": float, "str": str,
    "bool": bool, "range": range, "object": object,
}


class _Reader:
    """Shared state of one file: its name for messages."""

    def __init__(self, source: str):
        self.source = source

    def error(self, what: str) -> PickleFormatError:
        return PickleFormatError(f"{self.source}: {what}")

    # ---- tensors ----------------------------------------------------------------------------------

    def rebuild_tensor_v2(self, storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None,
                          metadata=None):
        if not isinstance(storage, Storage) or storage.array is None:
            raise self.error(f"_rebuild_tensor_v2: expected a torch storage, got {type(storage).__name__}")
        try:
            size = tuple(int(s) for s in size)
            stride = tuple(int(s) for s in stride)
            offset = int(storage_offset)
        except (TypeError, ValueError):
            raise self.error("_rebuild_tensor_v2: size/stride/offset are not integers") from None
        if len(size) != len(stride) or any(s < 0 for s in size) or any(s < 0 for s in stride) or offset < 0:
            raise self.error(f"_rebuild_tensor_v2: bad size {size} / stride {stride} / offset {offset}")
        arr = storage.array
        numel = int(np.prod(size, dtype=np.int64)) if size else 1
        if numel == 0:
            return np.zeros(size, dtype=arr.dtype)
        last = offset + sum((n - 1) * s for n, s in zip(size, stride))
        if last >= arr.shape[0]:
            raise self.error(f"_rebuild_tensor_v2: tensor of size {size}, stride {stride}, offset {offset} reaches "
                             f"element {last} of a storage of {arr.shape[0]} elements")
        if numel > max(arr.shape[0], MAX_EXPANDED_ELEMENTS):
            # more elements than the storage holds: a stride-0 / overlapping view, materialised only while small
            # (a 236-byte pickle could otherwise ask for 8 GiB)
            raise self.error(f"_rebuild_tensor_v2: tensor of size {size} (stride {stride}) views {numel} elements "
                             f"of a storage of {arr.shape[0]}; overlapping views above {MAX_EXPANDED_ELEMENTS} "
                             "elements are not expanded")
        contiguous = all(s == e for s, e in zip(stride, _contiguous_strides(size)))
        if contiguous:
            out = arr[offset:offset + numel].reshape(size)
        else:
            item = arr.dtype.itemsize
            out = np.ascontiguousarray(np.lib.stride_tricks.as_strided(
                arr[offset:], shape=size, strides=tuple(s * item for s in stride), writeable=False))
        return out

    def rebuild_tensor(self, storage, storage_offset, size, stride):  # pre-1.0 pickles
        return self.rebuild_tensor_v2(storage, storage_offset, size, stride)

    def rebuild_parameter(self, data, requires_grad=True, backward_hooks=None, state=None):
        if not isinstance(data, np.ndarray):
            raise self.error(f"_rebuild_parameter: expected a tensor, got {type(data).__name__}")
        return data

    def rebuild_from_type_v2(self, func, new_type, args, state=None):
        if not callable(func) or not isinstance(args, tuple):
            raise self.error("_rebuild_from_type_v2: bad arguments")
        return func(*args)

    # ---- storages (the embedded torch.save blobs) --------------------------------------------------

    def load_from_bytes(self, blob):
        if not isinstance(blob, (bytes, bytearray)):
            raise self.error(f"torch.storage._load_from_bytes: expected bytes, got {type(blob).__name__}")
        if blob[:2] == b"PK":
            return self._load_zip(bytes(blob))
        return self._load_legacy(bytes(blob))

    def _plain_load(self, f, what):
        try:
            return _RestrictedUnpickler(f, self).load()
        except PickleFormatError:
            raise
        except Exception as e:  # truncated / corrupt: EOFError, UnpicklingError, struct.error, ...
            raise self.error(f"torch blob: cannot read the {what} ({type(e).__name__}: {e})") from None

    def _load_legacy(self, blob: bytes):
        f = io.BytesIO(blob)
        magic = self._plain_load(f, "magic number")
        if magic != LEGACY_MAGIC:
            raise self.error(f"torch blob: magic number {magic!r} is not torch.save's {LEGACY_MAGIC:#x}")
        protocol = self._plain_load(f, "protocol version")
        if protocol != LEGACY_PROTOCOL:
            raise self.error(f"torch blob: protocol version {protocol!r}, expected {LEGACY_PROTOCOL}")
        sys_info = self._plain_load(f, "system info")
        if not isinstance(sys_info, dict):
            raise self.error("torch blob: system info is not a dict")
        little = sys_info.get("little_endian", True)
        storages: dict = {}

        def persistent_load(pid):
            if not isinstance(pid, tuple) or len(pid) < 5 or pid[0] != "storage":
                raise self.error(f"torch blob: unsupported persistent id {pid!r:.80}")
            _, stype, key, location, numel = pid[:5]
            view = pid[5] if len(pid) > 5 else None
            key = _ascii(key)
            root = self._storage(storages, stype, key, location, numel)
            if view is None:
                return root
            if not (isinstance(view, tuple) and len(view) == 3):
                raise self.error(f"torch blob: bad storage view {view!r:.80}")
            view_key, view_offset, view_size = _ascii(view[0]), int(view[1]), int(view[2])
            if view_key not in storages:
                v = Storage(root.dtype, view_size, view_key, root.location)
                v.view_of = (root, view_offset)
                storages[view_key] = v
            return storages[view_key]

        up = _RestrictedUnpickler(f, self, persistent_load)
        try:
            obj = up.load()
        except PickleFormatError:
            raise
        except Exception as e:
            raise self.error(f"torch blob: cannot read the object pickle ({type(e).__name__}: {e})") from None
        keys = self._plain_load(f, "storage key list")
        if not isinstance(keys, list):
            raise self.error("torch blob: storage key list is not a list")
        for key in keys:
            key = _ascii(key)
            st = storages.get(key)
            if st is None or hasattr(st, "view_of"):
                raise self.error(f"torch blob: storage key {key!r} was never referenced")
            head = f.read(8)
            if len(head) != 8:
                raise self.error(f"torch blob: truncated before the size of storage {key!r}")
            (count,) = struct.unpack("<q" if little else ">q", head)
            if count != st.numel:
                raise self.error(f"torch blob: storage {key!r} holds {count} elements, its id said {st.numel}")
            st.array = self._elements(f.read(_nbytes(st.dtype, count)), st.dtype, count, key, little)
        for st in storages.values():
            if hasattr(st, "view_of"):
                root, off = st.view_of
                if root.array is None or off < 0 or off + st.numel > root.array.shape[0]:
                    raise self.error(f"torch blob: storage view {st.key!r} lies outside its storage")
                st.array = root.array[off:off + st.numel]
            elif st.array is None:
                raise self.error(f"torch blob: storage {st.key!r} has no data")
        return obj

    def _load_zip(self, blob: bytes):
        try:
            zf = zipfile.ZipFile(io.BytesIO(blob))
            names = zf.namelist()
        except (zipfile.BadZipFile, ValueError, EOFError) as e:
            raise self.error(f"torch blob: corrupt zip archive ({e})") from None
        pkl = [n for n in names if n.endswith("/data.pkl") or n == "data.pkl"]
        if len(pkl) != 1:
            raise self.error("torch blob: zip archive without exactly one data.pkl")
        prefix = pkl[0][: -len("data.pkl")]
        little = True
        if prefix + "byteorder" in names:
            little = zf.read(prefix + "byteorder").strip() != b"big"
        storages: dict = {}

        def persistent_load(pid):
            if not isinstance(pid, tuple) or len(pid) < 5 or pid[0] != "storage":
                raise self.error(f"torch blob: unsupported persistent id {pid!r:.80}")
            _, stype, key, location, numel = pid[:5]
            key = _ascii(key)
            st = self._storage(storages, stype, key, location, numel)
            if st.array is None:
                member = prefix + "data/" + key
                if member not in names:
                    raise self.error(f"torch blob: zip archive lacks storage {member!r}")
                data = zf.read(member)
                count = len(data) // _itemsize(st.dtype)
                if count != st.numel:
                    raise self.error(f"torch blob: storage {key!r} holds {count} elements, its id said {st.numel}")
                st.array = self._elements(data, st.dtype, count, key, little)
            return st

        try:
            return _RestrictedUnpickler(io.BytesIO(zf.read(pkl[0])), self, persistent_load).load()
        except PickleFormatError:
            raise
        except Exception as e:
            raise self.error(f"torch blob: cannot read data.pkl ({type(e).__name__}: {e})") from None

    def _storage(self, storages, stype, key, location, numel):
        if not isinstance(stype, StorageType):
            raise self.error(f"torch blob: storage type {stype!r:.60} is not a torch storage class")
        if not isinstance(numel, int) or numel < 0:
            raise self.error(f"torch blob: storage {key!r} has a bad element count {numel!r}")
        st = storages.get(key)
        if st is None:
            st = Storage(stype.dtype, numel, key, _ascii(location))
            storages[key] = st
        elif st.numel != numel or st.dtype != stype.dtype:
            raise self.error(f"torch blob: storage {key!r} referenced with two different types/sizes")
        return st

    def _elements(self, data: bytes, dtype, count: int, key: str, little: bool):
        if len(data) != _nbytes(dtype, count):
            raise self.error(f"torch blob: storage {key!r} truncated ({len(data)} of {_nbytes(dtype, count)} bytes)")
        if dtype == "bf16":
            bits = np.frombuffer(data, dtype="<u2" if little else ">u2", count=count).astype(np.uint32)
            return (bits << 16).view(np.float32)
        dt = np.dtype(dtype)
        if not little and dt.itemsize > 1:
            dt = dt.newbyteorder(">")
        arr = np.frombuffer(data, dtype=dt, count=count)
        if not little and dt.itemsize > 1:
            arr = arr.astype(dt.newbyteorder("<"))
        return arr


def _contiguous_strides(size):
    strides, acc = [], 1
    for n in reversed(size):
        strides.append(acc)
        acc *= max(n, 1)
    return tuple(reversed(strides))


def _itemsize(dtype) -> int:
    return 2 if dtype == "bf16" else np.dtype(dtype).itemsize


def _nbytes(dtype, count: int) -> int:
    return _itemsize(dtype) * count


def _ascii(value) -> str:
    if isinstance(value, bytes):
        return value.decode("ascii", errors="replace")
    return str(value)


class _RestrictedUnpickler(pickle.Unpickler):
    """Resolves names to the stand-ins above; never imports a module named by the pickle."""

    def __init__(self, f, reader: _Reader, persistent_load=None):
        super().__init__(f)
        self._reader = reader

        def no_persistent_ids(pid):
            raise reader.error(f"unexpected persistent id {pid!r:.80} outside a torch blob")

        # An attribute, not a method: the C unpickler only consults what the instance holds at load time.
        self.persistent_load = persistent_load or no_persistent_ids

    def find_class(self, module, name):
        r = self._reader
        if name == "_reconstruct_persistent_obj" and module.split(".")[-1] == "persistence":
            return PersistentObject
        if module == "torch._utils":
            table = {"_rebuild_tensor_v2": r.rebuild_tensor_v2, "_rebuild_tensor": r.rebuild_tensor,
                     "_rebuild_parameter": r.rebuild_parameter,
                     "_rebuild_parameter_with_state": r.rebuild_parameter}
            if name in table:
                return table[name]
        if module == "torch._tensor" and name == "_rebuild_from_type_v2":
            return r.rebuild_from_type_v2
        if module == "torch.storage" and name == "_load_from_bytes":
            return r.load_from_bytes
        if module == "torch":
            if name in _STORAGE_DTYPES:
                return StorageType(name)
            if name in _TORCH_DTYPES:
                return TorchDtype(name)
            if name == "device":
                return _torch_device
            if name == "Size":
                return _torch_size
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        if module in ("builtins", "__builtin__") and name in _SAFE_BUILTINS:
            return _SAFE_BUILTINS[name]
        if module in ("copy_reg", "copyreg"):
            if name == "_reconstructor":
                return _copyreg_reconstructor
            if name == "__newobj__":
                return _copyreg_newobj
        if module == "_codecs" and name == "encode":
            return _codecs_encode
        if module in ("numpy.core.multiarray", "numpy._core.multiarray") and name in ("_reconstruct", "scalar"):
            return getattr(np.core.multiarray, name)
        if module == "numpy" and name in ("ndarray", "dtype"):
            return getattr(np, name)
        # Everything else (the official classes, dnnlib, torch.nn built-ins, ...) becomes a stub.
        return _stub_class(module, name)


def _load_stream(f, source: str):
    reader = _Reader(source)
    try:
        return _RestrictedUnpickler(f, reader).load()
    except PickleFormatError as e:
        # The stand-ins called by REDUCE (_codecs.encode, copyreg, _reconstruct_persistent_obj) do not know the
        # file: name it here, once.
        if str(e).startswith(source + ": "):
            raise
        raise reader.error(str(e)) from None
    except RecursionError:
        raise reader.error("pickle nests too deeply") from None
    except Exception as e:  # EOFError, UnpicklingError, struct.error, TypeError from a malformed REDUCE, ...
        raise reader.error(f"truncated or corrupt pickle ({type(e).__name__}: {e})") from None


def load_pickle_bytes(data: bytes, source: str = "<memory>"):
    """Unpickle one network pickle's bytes with the stand-ins above. Raises PickleFormatError naming `source`."""
    return _load_stream(io.BytesIO(data), source)


def load_pickle(path) -> object:
    """Read the network pickle at `path`, streaming (tensors are not held twice). See load_pickle_bytes."""
    path = str(path)
    try:
        f = open(path, "rb")
    except OSError as e:
        raise FileNotFoundError(f"{path}: cannot open ({e.strerror})") from None
    with f:
        return _load_stream(io.BufferedReader(f, 1 << 20), path)


# ---- walking modules like state_dict() -----------------------------------------------------------------

def module_state(obj):
    """The ``__dict__`` of a pickled torch module (persistent object or stub), or None if `obj` is not one."""
    if isinstance(obj, PersistentObject):
        state = obj.state
    elif isinstance(obj, Stub):
        state = obj.state
    else:
        return None
    if isinstance(state, dict) and ("_modules" in state or "_parameters" in state):
        return state
    return None


def class_name(obj) -> str:
    if isinstance(obj, PersistentObject):
        return obj.class_name
    if isinstance(obj, Stub):
        return obj.stub_name
    return type(obj).__name__


def state_dict(module, source: str = "<memory>", prefix: str = ""):
    """Dotted name -> numpy array of every parameter and persistent buffer, like torch's ``state_dict()``.

    Returns (OrderedDict, set of the names that are parameters (the rest are buffers), list of skipped
    non-persistent buffer names). None entries are skipped like torch.
    """
    out = collections.OrderedDict()
    params = set()
    skipped = []
    _walk(module, prefix, out, params, skipped, source, depth=0)
    return out, params, skipped


def _walk(module, prefix, out, params, skipped, source, depth):
    if depth > 64:
        raise PickleFormatError(f"{source}: module tree deeper than 64 levels at {prefix!r}")
    state = module_state(module)
    if state is None:
        raise PickleFormatError(f"{source}: {prefix.rstrip('.') or 'network'} is a {class_name(module)}, "
                                "expected a torch module (with _parameters/_buffers/_modules)")
    non_persistent = state.get("_non_persistent_buffers_set") or set()
    for field in ("_parameters", "_buffers"):
        table = state.get(field) or {}
        if not isinstance(table, dict):
            raise PickleFormatError(f"{source}: {prefix}{field} is a {type(table).__name__}, expected a dict")
        for name, value in table.items():
            if value is None:
                continue
            key = prefix + str(name)
            if field == "_buffers" and name in non_persistent:
                skipped.append(key)
                continue
            if not isinstance(value, np.ndarray):
                raise PickleFormatError(f"{source}: {key} is a {type(value).__name__}, expected a tensor")
            out[key] = value
            if field == "_parameters":
                params.add(key)
    children = state.get("_modules") or {}
    if not isinstance(children, dict):
        raise PickleFormatError(f"{source}: {prefix}_modules is a {type(children).__name__}, expected a dict")
    for name, child in children.items():
        if child is None:
            continue
        _walk(child, prefix + str(name) + ".", out, params, skipped, source, depth + 1)


def submodule(module, dotted: str):
    """The child module at `dotted` ("backbone.mapping"), or None."""
    cur = module
    for part in dotted.split("."):
        state = module_state(cur)
        if state is None:
            return None
        cur = (state.get("_modules") or {}).get(part)
        if cur is None:
            return None
    return cur


def init_kwargs(module) -> dict:
    """``_init_kwargs`` of a persistent module as a plain dict ({} when absent); nested EasyDicts flattened."""
    state = module_state(module)
    if state is None:
        return {}
    kw = state.get("_init_kwargs")
    return _plain(kw) if isinstance(kw, dict) else {}


def _plain(value, seen=None, count=None, depth=0):
    """value with Stubs / EasyDicts as plain dicts. A container met again is converted once (seen: id -> result,
    so shared sublists stay shared, not walked as a tree); depth and the values visited are bounded."""
    if seen is None:
        seen, count = {}, [0]
    count[0] += 1
    if depth > MAX_PLAIN_DEPTH or count[0] > MAX_PLAIN_NODES:
        raise PickleFormatError(f"_init_kwargs nested deeper than {MAX_PLAIN_DEPTH} levels or with more than "
                                f"{MAX_PLAIN_NODES} values")
    if not isinstance(value, (dict, list, tuple)):
        return value
    key = id(value)
    if key in seen:
        return seen[key]
    if isinstance(value, Stub):
        d = {}
        seen[key] = d
        for k, v in value.items():
            d[str(k)] = _plain(v, seen, count, depth + 1)
        for k, v in value.state.items():
            if str(k) not in d:
                d[str(k)] = _plain(v, seen, count, depth + 1)
        return d
    if isinstance(value, dict):
        d = {}
        seen[key] = d
        for k, v in value.items():
            d[str(k)] = _plain(v, seen, count, depth + 1)
        return d
    out = type(value)(_plain(v, seen, count, depth + 1) for v in value)
    seen[key] = out
    return out
