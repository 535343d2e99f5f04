"""perm batch: many hairstyles from one spec, on this machine (a process pool) or on a Dask cluster.

    python3 -m perm.batch SPEC.json [--out DIR] [--scheduler tcp://HOST:8786] [--workers N] [--shard I/N]
    python3 -m perm.batch --seeds 0-999 --out DIR [--roots N] [--points P] [--format ply] [--outputs hair,params]

One task is one style: θ and β drawn from its seeds (as the add-on's batch.py draws them), M(θ, β, roots) on the
worker, the hair file written; .blend files and Cycles renders by headless Blender running the add-on's
addon/perm_hair/batch.py in a subprocess on that worker. The model and head are loaded once per worker process.

Outputs land in the output folder under names that depend on the style only (style_<seed>[_<grid values>].ext),
each written to a temporary file in the same folder, synced and renamed, so a reader never sees half a file.
A manifest (manifest.jsonl, or manifest.shard-I-of-N.jsonl for a shard) gets one JSON line per finished style
with its seeds, parameters, SHA-256 of every output and timings; a re-run skips styles whose line matches the
spec and whose files exist. The same spec gives the same hair bytes on every worker (kernel set pinned with
"kernels" when the workers' CPUs differ; see docs/BATCH.md).

Spec (JSON; paths relative to the spec's folder; every key optional except out and seeds):
    out          output folder (shared by all workers on a cluster)
    seeds        "A-B" (inclusive), "1,5,9" or a list of integers: θ seed = β seed = seed
    grid         {key: [values]} every seed times every combination; keys: truncation, beta_seed, root_seed,
                 roots, points (beta_seed / root_seed values replace the seed's)
    truncation   ψ, 0..2 (0.7)        roots   strands per style (10000)    root_seed   roots' draw (0)
    points       points per strand, 4..100 (32)                             beta_rule   true (as the add-on)
    format       "ply" | "data" | "hair" | "obj" (ply)
    outputs      any of "hair", "params", "blend", "render" (["hair", "params"])
    render       {"samples": 16, "size": 512}
    blender      {"executable": "blender", "timeout_s": 900, "threads": 0 (Cycles threads; 0: all cores)}
    model        model file ('' : the shipped one)   head      head folder ('' : assets/head)
    kernels      "auto" or a kernel set (perm.system_info()['kernel_isas']) every worker uses
Exit status: 0 when every style is done, 1 when any failed (each is named), 2 for a bad spec or arguments,
130 on Ctrl-C (finished styles stay in the manifest).
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import itertools
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time

__all__ = ["Spec", "Style", "SpecError", "load_spec", "expand", "shard", "shard_from_env", "read_manifest",
           "run_style", "run", "main"]

FORMATS = ("ply", "data", "hair", "obj")
OUTPUTS = ("hair", "params", "blend", "render")
GRID_KEYS = ("truncation", "beta_seed", "root_seed", "roots", "points")
ADDON_ROOTS_MIN = 1000  # the add-on's HairParams limit: .blend and renders need at least this many roots


class SpecError(ValueError):
    """A bad spec or argument; the message names the key and what was expected."""


# ---- the spec ----
@dataclasses.dataclass(frozen=True)
class Style:
    """One hairstyle of a batch: its deterministic name and everything that decides its hair."""
    name: str
    index: int           # position in the whole spec (shards partition by it)
    seed: int            # θ seed
    beta_seed: int
    root_seed: int
    truncation: float    # ψ
    roots: int
    points: int
    beta_rule: bool

    def params(self) -> dict:
        return {"seed": self.seed, "beta_seed": self.beta_seed, "root_seed": self.root_seed,
                "truncation": self.truncation, "roots": self.roots, "points": self.points,
                "beta_rule": self.beta_rule}


@dataclasses.dataclass(frozen=True)
class Spec:
    out: str
    seeds: tuple
    grid: tuple = ()          # ((key, (values...)), ...) in key order
    truncation: float = 0.7
    roots: int = 10000
    root_seed: int = 0
    points: int = 32
    beta_rule: bool = True
    format: str = "ply"
    outputs: tuple = ("hair", "params")
    render_samples: int = 16
    render_size: int = 512
    blender: str = "blender"
    blender_timeout_s: float = 900.0
    blender_threads: int = 0  # Cycles threads (Blender's -t; 0: all cores)
    model: str = ""           # absolute path; '' = the shipped model
    head: str = ""            # absolute folder; '' = assets/head
    kernels: str = "auto"

    @classmethod
    def from_dict(cls, d: dict, base_dir: str = ".") -> "Spec":
        if not isinstance(d, dict):
            raise SpecError("spec: expected a JSON object, got %s" % type(d).__name__)
        known = {"out", "seeds", "grid", "truncation", "roots", "root_seed", "points", "beta_rule", "format",
                 "outputs", "render", "blender", "model", "head", "kernels"}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SpecError("spec: unknown key(s) %s (known: %s)" % (", ".join(unknown), ", ".join(sorted(known))))
        for key in ("out", "seeds"):
            if key not in d or d[key] in ("", None):
                raise SpecError("spec: '%s' is required" % key)

        def path(key, value):
            if not isinstance(value, str):
                raise SpecError("spec: %s: expected a path string, got %r" % (key, value))
            return "" if value == "" else os.path.abspath(os.path.join(base_dir, os.path.expanduser(value)))

        fields = {"out": path("out", d["out"]), "seeds": tuple(parse_seeds(d["seeds"]))}
        for key in ("truncation",):
            if key in d:
                fields[key] = _number(key, d[key], 0.0, 2.0)
        for key, lo, hi in (("roots", 1, 1_000_000), ("root_seed", 0, 2 ** 31 - 1), ("points", 4, 100)):
            if key in d:
                fields[key] = _integer(key, d[key], lo, hi)
        if "beta_rule" in d:
            if not isinstance(d["beta_rule"], bool):
                raise SpecError("spec: beta_rule: expected true or false, got %r" % (d["beta_rule"],))
            fields["beta_rule"] = d["beta_rule"]
        if "format" in d:
            if d["format"] not in FORMATS:
                raise SpecError("spec: format: expected one of %s, got %r" % (", ".join(FORMATS), d["format"]))
            fields["format"] = d["format"]
        if "outputs" in d:
            outs = d["outputs"].split(",") if isinstance(d["outputs"], str) else d["outputs"]
            if not isinstance(outs, (list, tuple)) or not outs or any(o not in OUTPUTS for o in outs):
                raise SpecError("spec: outputs: expected a non-empty list of %s, got %r" % (", ".join(OUTPUTS),
                                                                                            d["outputs"]))
            fields["outputs"] = tuple(o for o in OUTPUTS if o in outs)
        if "grid" in d:
            fields["grid"] = _grid(d["grid"])
        render = d.get("render", {})
        if not isinstance(render, dict) or set(render) - {"samples", "size"}:
            raise SpecError("spec: render: expected {\"samples\": S, \"size\": PX}, got %r" % (render,))
        if "samples" in render:
            fields["render_samples"] = _integer("render.samples", render["samples"], 1, 65536)
        if "size" in render:
            fields["render_size"] = _integer("render.size", render["size"], 16, 16384)
        blender = d.get("blender", {})
        if isinstance(blender, str):
            blender = {"executable": blender}
        if not isinstance(blender, dict) or set(blender) - {"executable", "timeout_s", "threads"}:
            raise SpecError("spec: blender: expected {\"executable\": PATH, \"timeout_s\": S, \"threads\": N}, "
                            "got %r" % (blender,))
        if "executable" in blender:
            exe = blender["executable"]
            fields["blender"] = path("blender.executable", exe) if os.sep in str(exe) else str(exe)
        if "timeout_s" in blender:
            fields["blender_timeout_s"] = _number("blender.timeout_s", blender["timeout_s"], 1.0, 1e6)
        if "threads" in blender:
            fields["blender_threads"] = _integer("blender.threads", blender["threads"], 0, 1024)
        for key in ("model", "head"):
            if key in d:
                fields[key] = path(key, d[key])
        if "kernels" in d:
            if not isinstance(d["kernels"], str) or not d["kernels"]:
                raise SpecError("spec: kernels: expected 'auto' or a kernel set name, got %r" % (d["kernels"],))
            fields["kernels"] = d["kernels"]
        spec = cls(**fields)
        spec.check()
        return spec

    def check(self):
        """Cross-key rules, and the files the spec names, checked where the batch starts."""
        if ("blend" in self.outputs or "render" in self.outputs):
            for st in expand(self):
                if st.roots < ADDON_ROOTS_MIN:
                    raise SpecError("spec: roots: .blend and render outputs go through the add-on, which needs at "
                                    "least %d roots (style %s has %d)" % (ADDON_ROOTS_MIN, st.name, st.roots))
                if st.beta_seed != st.seed or st.root_seed != 0:
                    raise SpecError("spec: .blend and render outputs go through the add-on's batch.py, which draws "
                                    "beta from the style's own seed and roots from root seed 0: beta_seed and "
                                    "root_seed (grid or spec) work with outputs hair, params only (style %s)"
                                    % st.name)
        if self.model and not os.path.isfile(self.model):
            raise SpecError("spec: model: file not found: %s" % self.model)
        if self.head and not os.path.isfile(os.path.join(self.head, "head.obj")):
            raise SpecError("spec: head: %s is not a head folder (no head.obj; make one with perm head)" % self.head)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["seeds"] = _seed_text(self.seeds)
        d["grid"] = {k: list(v) for k, v in self.grid}
        return d


def _number(key, v, lo, hi):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not (lo <= v <= hi):
        raise SpecError("spec: %s: expected a number in %g..%g, got %r" % (key, lo, hi, v))
    return float(v)


def _integer(key, v, lo, hi):
    if isinstance(v, bool) or not isinstance(v, int) or not (lo <= v <= hi):
        raise SpecError("spec: %s: expected an integer in %d..%d, got %r" % (key, lo, hi, v))
    return int(v)


def _grid(g):
    if not isinstance(g, dict) or not g:
        raise SpecError("spec: grid: expected an object {key: [values]} with keys among %s" % ", ".join(GRID_KEYS))
    out = []
    for key in sorted(g):
        if key not in GRID_KEYS:
            raise SpecError("spec: grid: unknown key %r (expected %s)" % (key, ", ".join(GRID_KEYS)))
        values = g[key]
        if not isinstance(values, list) or not values:
            raise SpecError("spec: grid: %s: expected a non-empty list, got %r" % (key, values))
        if key == "truncation":
            vals = tuple(_number("grid.truncation", v, 0.0, 2.0) for v in values)
        else:
            lo, hi = {"beta_seed": (0, 2 ** 31 - 1), "root_seed": (0, 2 ** 31 - 1), "roots": (1, 1_000_000),
                      "points": (4, 100)}[key]
            vals = tuple(_integer("grid." + key, v, lo, hi) for v in values)
        if len(set(vals)) != len(vals):
            raise SpecError("spec: grid: %s: a value appears twice in %r" % (key, values))
        out.append((key, vals))
    return tuple(out)


MAX_SEEDS = 1_000_000  # styles in one spec


def parse_seeds(value) -> list:
    """'A-B' (inclusive), '1,5,9', '0-9,20-29' or a list of integers -> the seeds, in order, each once."""
    if isinstance(value, list):
        if not value or any(isinstance(s, bool) or not isinstance(s, int) for s in value):
            raise SpecError("spec: seeds: expected a non-empty list of integers, got %r" % (value,))
        seeds = list(value)
    elif isinstance(value, (str, int)) and not isinstance(value, bool):
        seeds = []
        for part in str(value).split(","):
            part = part.strip()
            try:
                if "-" in part[1:]:
                    a, b = (int(x) for x in part.split("-", 1))
                    if b < a:
                        raise SpecError("spec: seeds: range %s runs backwards" % part)
                    if a < 0 or b > 2 ** 31 - 1:
                        raise SpecError("spec: seeds: expected integers in 0..2147483647, got %r" % (value,))
                    if len(seeds) + (b - a + 1) > MAX_SEEDS:  # checked before the list is made
                        raise SpecError("spec: seeds: more than %d styles in one spec (split it into shards)"
                                        % MAX_SEEDS)
                    seeds.extend(range(a, b + 1))
                else:
                    seeds.append(int(part))
            except ValueError as err:
                if isinstance(err, SpecError):
                    raise
                raise SpecError("spec: seeds: expected A-B or a comma list of integers, got %r" % (value,)) from None
    else:
        raise SpecError("spec: seeds: expected 'A-B', '1,5,9' or a list of integers, got %r" % (value,))
    if len(seeds) > MAX_SEEDS:
        raise SpecError("spec: seeds: more than %d styles in one spec (split it into shards)" % MAX_SEEDS)
    if min(seeds) < 0 or max(seeds) > 2 ** 31 - 1:
        raise SpecError("spec: seeds: expected integers in 0..2147483647, got %r" % (value,))
    seen = set()
    for s in seeds:
        if s in seen:
            raise SpecError("spec: seeds: seed %d appears twice" % s)
        seen.add(s)
    return seeds


def _seed_text(seeds) -> str:
    """The shortest 'A-B,C' text of the seeds (in their order)."""
    parts, i = [], 0
    while i < len(seeds):
        j = i
        while j + 1 < len(seeds) and seeds[j + 1] == seeds[j] + 1:
            j += 1
        parts.append(str(seeds[i]) if i == j else "%d-%d" % (seeds[i], seeds[j]))
        i = j + 1
    return ",".join(parts)


def _grid_suffix(key, v) -> str:
    return {"truncation": "_psi%g", "beta_seed": "_b%05d", "root_seed": "_r%d", "roots": "_n%d",
            "points": "_p%d"}[key] % v


def expand(spec: Spec) -> list:
    """Every style of the spec, in a fixed order (seed-major, then the grid in key order)."""
    keys = [k for k, _ in spec.grid]
    combos = list(itertools.product(*[v for _, v in spec.grid])) if spec.grid else [()]
    styles = []
    for seed in spec.seeds:
        for combo in combos:
            over = dict(zip(keys, combo))
            name = "style_%05d" % seed + "".join(_grid_suffix(k, over[k]) for k in keys)
            styles.append(Style(name=name, index=len(styles), seed=seed, beta_seed=over.get("beta_seed", seed),
                                root_seed=over.get("root_seed", spec.root_seed),
                                truncation=float(over.get("truncation", spec.truncation)),
                                roots=over.get("roots", spec.roots), points=over.get("points", spec.points),
                                beta_rule=spec.beta_rule))
    return styles


def load_spec(path: str, overrides: dict | None = None) -> Spec:
    """The spec in a JSON file (None: from overrides alone), with command-line overrides applied (paths in
    overrides are relative to the current folder)."""
    d, base = {}, os.getcwd()
    if path:
        try:
            with open(path, encoding="utf-8") as f:
                d = json.load(f)
        except FileNotFoundError:
            raise SpecError("spec: file not found: %s" % path) from None
        except json.JSONDecodeError as err:
            raise SpecError("spec: %s: not valid JSON (line %d column %d: %s)" % (path, err.lineno, err.colno,
                                                                                 err.msg)) from None
        except UnicodeDecodeError as err:
            raise SpecError("spec: %s: not UTF-8 text (byte %d)" % (path, err.start)) from None
        except RecursionError:
            raise SpecError("spec: %s: nested too deeply to be a spec" % path) from None
        except OSError as err:
            raise SpecError("spec: %s: cannot be read (%s)" % (path, err.strerror or err)) from None
        if not isinstance(d, dict):
            raise SpecError("spec: %s: expected a JSON object at the top" % path)
        base = os.path.dirname(os.path.abspath(path))
        for key in ("out", "model", "head"):
            if isinstance(d.get(key), str) and d[key]:
                d[key] = os.path.join(base, os.path.expanduser(d[key]))
        if isinstance(d.get("blender"), dict) and os.sep in str(d["blender"].get("executable", "")):
            d["blender"]["executable"] = os.path.join(base, d["blender"]["executable"])
    d.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return Spec.from_dict(d, os.getcwd())


# ---- shards (Slurm arrays) ----
def shard(styles: list, index: int, count: int) -> list:
    """Shard index of count: every count-th style starting at index (a partition: each style in one shard)."""
    if not (isinstance(count, int) and count >= 1 and isinstance(index, int) and 0 <= index < count):
        raise SpecError("shard: expected I/N with 0 <= I < N, got %r/%r" % (index, count))
    return [s for s in styles if s.index % count == index]


def parse_shard(text: str):
    try:
        i, n = (int(x) for x in str(text).split("/"))
    except ValueError:
        raise SpecError("--shard: expected I/N (e.g. 3/10: the fourth of ten shards), got %r" % text) from None
    shard([], i, n)
    return i, n


def shard_from_env(environ=os.environ):
    """(I, N) of a Slurm array task (SLURM_ARRAY_TASK_ID / _COUNT, counted from _MIN in steps of _STEP), or None."""
    if "SLURM_ARRAY_TASK_ID" not in environ:
        return None
    try:
        tid = int(environ["SLURM_ARRAY_TASK_ID"])
        count = int(environ["SLURM_ARRAY_TASK_COUNT"])
        lo = int(environ.get("SLURM_ARRAY_TASK_MIN", "0"))
        step = int(environ.get("SLURM_ARRAY_TASK_STEP", "1") or "1")
    except (KeyError, ValueError):
        raise SpecError("Slurm array: SLURM_ARRAY_TASK_ID is set but SLURM_ARRAY_TASK_COUNT (and _MIN, _STEP) are "
                        "not integers: %r" % {k: environ.get(k) for k in ("SLURM_ARRAY_TASK_ID",
                                                                          "SLURM_ARRAY_TASK_COUNT",
                                                                          "SLURM_ARRAY_TASK_MIN",
                                                                          "SLURM_ARRAY_TASK_STEP")}) from None
    if step < 1 or (tid - lo) % step:
        raise SpecError("Slurm array: task %d is not on the array's grid (min %d, step %d)" % (tid, lo, step))
    index = (tid - lo) // step
    shard([], index, count)
    return index, count


# ---- atomic files and the manifest ----
def _fsync_dir(folder):
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _temp_name(path) -> str:
    d, base = os.path.split(path)
    return os.path.join(d, ".%s.tmp-%s-%d-%s" % (base, socket.gethostname(), os.getpid(), os.urandom(4).hex()))


def write_atomic(path: str, data: bytes) -> None:
    """path holds data or its old content, never a part: a temporary file in the same folder, synced, renamed."""
    tmp = _temp_name(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_dir(os.path.dirname(os.path.abspath(path)))


def _move_atomic(src: str, dst: str) -> None:
    """A finished file (same file system) to its final name, synced first."""
    with open(src, "rb") as f:
        os.fsync(f.fileno())
    os.replace(src, dst)


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def manifest_name(shard_of=None) -> str:
    return "manifest.jsonl" if shard_of is None else "manifest.shard-%04d-of-%04d.jsonl" % shard_of


def read_manifest(out_dir: str) -> dict:
    """{style name: its latest record} from every manifest*.jsonl in out_dir. A torn last line (a run killed while
    writing it), or any line that is not a JSON object with a string "name", is ignored: that style is simply not
    done."""
    records = {}
    if not os.path.isdir(out_dir):
        return records
    for fn in sorted(os.listdir(out_dir)):
        if not (fn.startswith("manifest") and fn.endswith(".jsonl")):
            continue
        with open(os.path.join(out_dir, fn), "rb") as f:
            for line in f:
                try:  # not UTF-8, not JSON, nested past the parser's depth: not a record
                    rec = json.loads(line.decode("utf-8"))
                except (UnicodeDecodeError, ValueError, RecursionError):
                    continue
                if isinstance(rec, dict) and isinstance(rec.get("name"), str):
                    records[rec["name"]] = rec
    return records


class Manifest:
    """Appends one JSON line per finished style, flushed and synced. One writer per file (the client), held by
    an exclusive lock: a second run on the same folder and shard is refused instead of making the same styles."""

    def __init__(self, path):
        import fcntl
        self.path = path
        self._f = open(path, "a", encoding="utf-8")
        try:
            fcntl.flock(self._f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self._f.close()
            raise SpecError("%s is being written by another perm batch run (wait for it, or give this one another "
                            "--out or --shard)" % path) from None

    def append(self, record: dict):
        self._f.write(json.dumps(record, sort_keys=True) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def close(self):
        self._f.close()


def is_done(record, style: Style, job: dict) -> bool:
    """A manifest record counts when it is this style's parameters, model and requested outputs, and its files
    are still there."""
    if not record or record.get("params") != style.params() or record.get("model_sha256") != job["model_sha256"]:
        return False
    files = record.get("files", {})
    for kind in job["outputs"]:
        if kind not in files or not os.path.isfile(os.path.join(job["out"], files[kind]["file"])):
            return False
    return True


# ---- the worker side ----
_worker_lock = threading.Lock()
_worker_cache: dict = {}


def _undo_malloc_trim():
    """Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536, which also fixes glibc's mmap threshold at
    128 KiB: every large temporary of the model is then a fresh mmap, and a style took 1.8x as long here. Keep
    buffers up to 64 MiB on the heap again (the memory still goes back to the OS above 64 MiB free)."""
    if not os.environ.get("MALLOC_TRIM_THRESHOLD_") or not sys.platform.startswith("linux"):
        return
    try:
        import ctypes
        libc = ctypes.CDLL("libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3
        libc.mallopt(m_mmap_threshold, 64 << 20)
        libc.mallopt(m_trim_threshold, 64 << 20)
    except (OSError, AttributeError):
        pass


def _worker_state(job):
    """(model, head, roots cache, load seconds): loaded once per worker process and (model, head, kernels)."""
    import perm
    key = (job["model"], job["head"], job["kernels"])
    with _worker_lock:
        state = _worker_cache.get(key)
        if state is None:
            t0 = time.perf_counter()
            _undo_malloc_trim()
            if job["kernels"] != "auto":
                perm.set_kernel_isa(job["kernels"])
            head_dir = job["head"] or None
            model = perm.Model.load(job["model"], head_dir=head_dir)
            model.sample_theta(0, truncation=1.0)  # the first draw builds the model's lazy state (~3 s): here, once
            from perm import params as perm_params
            state = {"model": model, "head": perm.default_head(head_dir), "roots": {},
                     "model_id": perm_params.model_identity(model, job["model"]),  # hashes the file: once
                     "load_s": time.perf_counter() - t0, "lock": threading.Lock()}
            _worker_cache[key] = state
            return state, state["load_s"]
        return state, 0.0


def _roots(state, count, seed):
    key = (count, seed)
    if key not in state["roots"]:
        if len(state["roots"]) >= 4:
            state["roots"].pop(next(iter(state["roots"])))
        pos = state["head"].sample_roots(int(count), int(seed))[0]
        import numpy as np
        state["roots"][key] = np.ascontiguousarray(pos, np.float32)
    return state["roots"][key]


def latents(model, style: Style):
    """(θ, β) in W+ as the add-on draws them: θ = T(seed, ψ); β = B(beta_seed | θ seed's haircut at ψ 1) under
    the model's β rejection rule (beta_rule), else from beta_seed alone."""
    import numpy as np
    theta = np.asarray(model.sample_theta(style.seed, truncation=style.truncation), np.float32)
    if style.beta_rule and model.beta_rejection() is not None:
        beta = model.sample_beta(style.beta_seed, np.asarray(model.sample_theta(style.seed, truncation=1.0),
                                                             np.float32))
    else:
        beta = model.sample_beta(style.beta_seed)
    return theta, np.asarray(beta, np.float32)


def run_style(style: Style, job: dict) -> dict:
    """Make one style's outputs in job['out'] and return its manifest record (raises on failure)."""
    import numpy as np
    import perm
    from perm import params as perm_params

    t_start = time.perf_counter()
    state, load_s = _worker_state(job)
    model = state["model"]
    out = job["out"]
    stem = os.path.join(out, style.name)
    files, timings = {}, {"load_s": round(load_s, 4)}
    with state["lock"]:  # one model call at a time per process (threads of one Dask worker share it)
        t0 = time.perf_counter()
        roots = _roots(state, style.roots, style.root_seed)
        theta, beta = latents(model, style)
        t1 = time.perf_counter()
        pts, report = model.generate_points(theta, beta, roots, style.points, filter=True)
        t2 = time.perf_counter()
    timings["latents_s"] = round(t1 - t0, 4)
    timings["generate_s"] = round(t2 - t1, 4)
    if "hair" in job["outputs"]:
        data = perm.io.encode_hair(perm.Strands.from_array(np.ascontiguousarray(pts, np.float32)), job["format"])
        path = stem + "." + job["format"]
        write_atomic(path, data)
        files["hair"] = {"file": os.path.basename(path), "sha256": hashlib.sha256(data).hexdigest(),
                         "bytes": len(data)}
    if "params" in job["outputs"]:
        p = perm_params.Params(theta=theta, beta=beta, config=str(model.name), model=job["model"],
                               model_id=dict(state["model_id"]), theta_seed=style.seed, beta_seed=style.beta_seed,
                               root_seed=style.root_seed, truncation=style.truncation)
        p.extra.update(style=style.name, roots_count=style.roots, points=style.points, beta_rule=style.beta_rule,
                       report={k: (v if isinstance(v, (int, float, str, bool)) else str(v))
                               for k, v in dict(report).items()})
        path = stem + ".json"
        tmp = _temp_name(path)
        perm_params.save_json(tmp, p, model)
        _move_atomic(tmp, path)
        files["params"] = {"file": os.path.basename(path), "sha256": sha256_file(path),
                           "bytes": os.path.getsize(path)}
    t3 = time.perf_counter()
    timings["write_s"] = round(t3 - t2, 4)
    if "blend" in job["outputs"] or "render" in job["outputs"]:
        files.update(_blender_outputs(style, job, files.get("hair")))
        timings["blender_s"] = round(time.perf_counter() - t3, 4)
    timings["total_s"] = round(time.perf_counter() - t_start, 4)
    return {"name": style.name, "index": style.index, "params": style.params(), "model_sha256": job["model_sha256"],
            "files": files, "timings": timings, "kept": int(dict(report).get("kept", -1)),
            "worker": "%s:%d" % (socket.gethostname(), os.getpid()),
            "kernel_isa": perm.system_info()["kernel_isa"], "finished": time.time()}


def _blender_outputs(style: Style, job: dict, hair) -> dict:
    """The .blend and/or render of one style by headless Blender running the add-on's batch.py into a temporary
    folder inside the output folder, then renamed into place. hair: our hair file's entry, compared with the
    hair the add-on exported from the scene it saved (blend_hair_matches in the record)."""
    import shutil
    import perm
    out = job["out"]
    tmp = tempfile.mkdtemp(prefix=".%s.blender-" % style.name, dir=out)
    try:
        cmd = [job["blender"], "-b", "--factory-startup", "--python-exit-code", "1", "-t", str(job["blender_threads"]),
               "-P", job["addon_batch"], "--",
               "--seeds", str(style.seed), "--out", tmp, "--roots", str(style.roots), "--points", str(style.points),
               "--format", job["format"], "--truncation", repr(style.truncation), "--model", job["model"]]
        if "render" in job["outputs"]:
            cmd += ["--render", "--samples", str(job["render_samples"]), "--size", str(job["render_size"])]
        if not style.beta_rule:
            cmd.append("--no-beta-rule")
        env = dict(os.environ)
        env["PERM_PYTHONPATH"] = os.path.dirname(os.path.dirname(os.path.abspath(perm.__file__)))
        env.setdefault("PERM_ASSETS_DIR", perm.assets_dir())
        if job["kernels"] != "auto":
            env["PERM_ISA"] = job["kernels"]
        try:
            proc = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  timeout=job["blender_timeout_s"], check=False)
        except FileNotFoundError:
            raise RuntimeError("Blender not found: %r (set blender.executable in the spec)" % job["blender"]) from None
        except subprocess.TimeoutExpired:
            raise RuntimeError("Blender ran past %g s (blender.timeout_s)" % job["blender_timeout_s"]) from None
        log = proc.stdout.decode("utf-8", "replace")
        stem = "style_%05d" % style.seed
        if proc.returncode != 0:
            tail = "\n".join(l for l in log.splitlines() if not l.startswith("Fra:"))[-1500:]
            raise RuntimeError("Blender exited with %d:\n%s" % (proc.returncode, tail))
        files = {}
        for kind, ext in (("blend", ".blend"), ("render", ".png")):
            if kind not in job["outputs"]:
                continue
            src = os.path.join(tmp, stem + ext)
            if not os.path.isfile(src):
                raise RuntimeError("Blender wrote no %s (log tail: %s)" % (stem + ext, log[-800:]))
            dst = os.path.join(out, style.name + ext)
            digest, size = sha256_file(src), os.path.getsize(src)
            _move_atomic(src, dst)
            files[kind] = {"file": os.path.basename(dst), "sha256": digest, "bytes": size}
        exported = os.path.join(tmp, stem + "." + job["format"])
        if hair is not None and os.path.isfile(exported):
            files["blend"]["hair_matches"] = sha256_file(exported) == hair["sha256"]
        _fsync_dir(out)
        return files
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def probe_worker(job: dict) -> dict:
    """What a worker needs before it gets styles: perm importable, the model and head there, out writable."""
    import perm
    problems = []
    if not os.path.isdir(job["out"]) or not os.access(job["out"], os.W_OK):
        problems.append("output folder %s is missing or not writable (a cluster needs a shared folder)" % job["out"])
    if not os.path.isfile(job["model"]):
        problems.append("model file %s not found" % job["model"])
    if job["head"] and not os.path.isfile(os.path.join(job["head"], "head.obj")):
        problems.append("head folder %s not found" % job["head"])
    if job["kernels"] != "auto" and job["kernels"] not in perm.system_info()["kernel_isas"]:
        problems.append("kernel set %s not available on this CPU (it has %s)" % (
            job["kernels"], ", ".join(perm.system_info()["kernel_isas"])))
    if "blend" in job["outputs"] or "render" in job["outputs"]:
        import shutil
        if shutil.which(job["blender"]) is None:
            problems.append("Blender %r not found" % job["blender"])
        if not os.path.isfile(job["addon_batch"]):
            problems.append("the add-on's batch script %s not found" % job["addon_batch"])
    return {"host": socket.gethostname(), "pid": os.getpid(), "perm": perm.__version__, "problems": problems}


# ---- progress ----
class Progress:
    """One status line: done / total, rate over this run's styles, ETA; redrawn in place on a terminal, else a
    line every 10 % or 10 s."""

    def __init__(self, total: int, skipped: int, stream=sys.stderr):
        self.total, self.skipped, self.stream = total, skipped, stream
        self.done = self.failed = 0
        self.t0 = time.monotonic()
        self._last_line, self._last_pct = 0.0, -1
        self.tty = hasattr(stream, "isatty") and stream.isatty()

    def line(self) -> str:
        finished = self.done + self.failed
        todo = self.total - self.skipped
        elapsed = time.monotonic() - self.t0
        rate = finished / elapsed if elapsed > 0 else 0.0
        eta = (todo - finished) / rate if rate > 0 else float("nan")
        pct = 100.0 * (finished + self.skipped) / self.total if self.total else 100.0
        return "batch: %d/%d %5.1f%% | %.2f styles/s | ETA %s | %d failed" % (
            finished + self.skipped, self.total, pct, rate, _clock(eta), self.failed)

    def update(self, ok: bool, force=False):
        if ok:
            self.done += 1
        else:
            self.failed += 1
        self.show(force)

    def show(self, force=False):
        now = time.monotonic()
        if self.tty:
            self.stream.write("\r" + self.line() + "\033[K")
        else:
            finished = self.done + self.failed
            todo = max(1, self.total - self.skipped)
            pct = int(10 * finished / todo)
            if not (force or pct != self._last_pct or now - self._last_line >= 10.0):
                return
            self._last_pct = pct
            self.stream.write(self.line() + "\n")
        self._last_line = now
        self.stream.flush()

    def end(self):
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _clock(seconds) -> str:
    if seconds != seconds or seconds == float("inf"):
        return "--:--"
    s = int(round(seconds))
    return "%d:%02d:%02d" % (s // 3600, s // 60 % 60, s % 60)


# ---- runners ----
def _failure(style: Style, err) -> dict:
    return {"name": style.name, "error": "%s: %s" % (type(err).__name__, err)}


def run_local(todo: list, job: dict, workers: int, retries: int, on_record, on_failure):
    """todo on a pool of `workers` spawned processes, one style in flight per process. A process that dies breaks
    the pool: it is rebuilt and the styles that were in flight run again (each at most retries + 1 times)."""
    import collections
    import concurrent.futures as cf
    import multiprocessing
    ctx = multiprocessing.get_context("spawn")  # no fork of a process holding OpenMP threads
    attempts = {s.name: 0 for s in todo}
    pending = collections.deque(todo)

    def again_or_fail(s, err):
        if attempts[s.name] <= retries:
            pending.appendleft(s)
        else:
            on_failure(_failure(s, err))

    while pending:
        pool = cf.ProcessPoolExecutor(max_workers=max(1, min(workers, len(pending))), mp_context=ctx)
        inflight = {}
        try:
            while pending or inflight:
                while pending and len(inflight) < workers:
                    s = pending.popleft()
                    attempts[s.name] += 1
                    inflight[pool.submit(run_style, s, job)] = s
                finished, _ = cf.wait(inflight, return_when=cf.FIRST_COMPLETED)
                broken = False
                for fut in finished:
                    s = inflight.pop(fut)
                    try:
                        rec = fut.result()
                    except cf.process.BrokenProcessPool as err:
                        broken = True
                        again_or_fail(s, RuntimeError("its worker process died (%s)" % err))
                    except Exception as err:  # noqa: BLE001 - a style's failure is reported, the batch goes on
                        again_or_fail(s, err)
                    else:
                        rec["attempts"] = attempts[s.name]
                        on_record(rec)
                if broken:  # every style still in flight went down with the pool
                    for s in inflight.values():
                        again_or_fail(s, RuntimeError("a worker process of the pool died"))
                    inflight.clear()
                    break
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)


def _suspicious_counts(dask_scheduler=None, keys=()):
    """On the scheduler: how many times each task's worker died under it."""
    out = {}
    for k in keys:
        ts = dask_scheduler.tasks.get(k)
        out[k] = 0 if ts is None else int(ts.suspicious)
    return out


def _has_bokeh(dask_scheduler=None):
    import importlib.util
    return importlib.util.find_spec("bokeh") is not None


def _dashboard(client, info) -> str:
    """Where to watch the cluster: the dashboard, or its plain pages when the scheduler lacks bokeh (Debian 12
    packages none)."""
    if "dashboard" not in info.get("services", {}):
        return "no dashboard"
    link = client.dashboard_link
    if client.run_on_scheduler(_has_bokeh):
        return "dashboard: %s" % link
    return "dashboard: %s (workers and tasks; the live /status page needs bokeh on the scheduler's machine)" % (
        link.rsplit("/status", 1)[0] + "/info/main/workers.html")


def run_dask(todo: list, job: dict, scheduler: str, retries: int, on_record, on_failure, log=print):
    """todo as Dask tasks (one per style) on the cluster at `scheduler`. A task whose worker dies is rerun on
    another worker by the scheduler (up to distributed.scheduler.allowed-failures times); one that raises is
    retried `retries` times. Records get worker_deaths: how many workers died while holding the style."""
    from distributed import Client, as_completed
    client = Client(scheduler, timeout="30s")
    try:
        info = client.scheduler_info()
        n_workers = len(info.get("workers", {}))
        threads = sum(w.get("nthreads", 0) for w in info.get("workers", {}).values())
        log("batch: Dask scheduler %s, %d workers (%d threads); %s" % (
            scheduler, n_workers, threads, _dashboard(client, info)))
        if n_workers == 0:
            log("batch: no worker connected yet: styles wait for the first `dask worker %s`" % scheduler)
        for addr, probe in client.run(probe_worker, job).items():
            if probe["problems"]:
                raise SpecError("worker %s (%s): %s" % (addr, probe["host"], "; ".join(probe["problems"])))
        token = hashlib.sha256(json.dumps(job, sort_keys=True).encode()).hexdigest()[:12]
        keys = ["perm-style-%s-%s" % (s.name, token) for s in todo]
        futures = client.map(run_style, todo, job=job, key=keys, retries=retries, pure=False)
        by_key = {f.key: s for f, s in zip(futures, todo)}
        done = as_completed(futures, with_results=False)
        for batch in done.batches():
            counts = client.run_on_scheduler(_suspicious_counts, keys=[f.key for f in batch])
            for fut in batch:
                s = by_key[fut.key]
                if fut.status == "finished":
                    rec = fut.result()
                    rec["worker_deaths"] = counts.get(fut.key, 0)
                    on_record(rec)
                else:
                    err = fut.exception() if fut.status == "error" else None
                    on_failure(_failure(s, err if err is not None else RuntimeError("its task was %s" % fut.status)))
                fut.release()
    finally:
        client.close()


def _job(spec: Spec) -> dict:
    """What every task needs, resolved once on the client (absolute paths, the model's hash)."""
    import perm
    model = spec.model or perm.default_model_path()
    if not model:
        raise SpecError("spec: model: none given and none shipped in assets/models/")
    try:
        assets = perm.assets_dir()
        addon_batch = os.path.join(os.path.dirname(assets), "addon", "perm_hair", "batch.py")
    except FileNotFoundError:
        addon_batch = ""
    return {"out": spec.out, "model": os.path.abspath(model), "model_sha256": sha256_file(model),
            "head": spec.head, "format": spec.format, "outputs": list(spec.outputs), "kernels": spec.kernels,
            "render_samples": spec.render_samples, "render_size": spec.render_size, "blender": spec.blender,
            "blender_timeout_s": spec.blender_timeout_s, "blender_threads": spec.blender_threads,
            "addon_batch": addon_batch}


def run(spec: Spec, scheduler: str = "", workers: int = 0, retries: int = 2, shard_of=None, limit: int = 0,
        log=print, progress_stream=sys.stderr) -> dict:
    """Run (the shard of) a spec. Returns the summary {'total', 'done', 'skipped', 'failed': [{name, error}],
    'seconds', 'manifest'}."""
    styles = expand(spec)
    if shard_of is not None:
        styles = shard(styles, *shard_of)
    os.makedirs(spec.out, exist_ok=True)
    job = _job(spec)
    if "blend" in spec.outputs or "render" in spec.outputs:
        if not os.path.isfile(job["addon_batch"]):
            raise SpecError("blend/render outputs need the add-on's batch script (addon/perm_hair/batch.py beside "
                            "assets/), not found at %r" % job["addon_batch"])
    manifest = Manifest(os.path.join(spec.out, manifest_name(shard_of)))  # locked before it is read
    try:
        records = read_manifest(spec.out)
        write_atomic(os.path.join(spec.out, "spec.json"),
                     (json.dumps(spec.to_dict(), indent=1, sort_keys=True) + "\n").encode())
    except BaseException:
        manifest.close()
        raise
    todo = [s for s in styles if not is_done(records.get(s.name), s, job)]
    skipped = len(styles) - len(todo)
    if limit:
        todo = todo[:limit]
    summary = {"total": len(styles), "done": 0, "skipped": skipped, "failed": [], "retried": [],
               "manifest": manifest.path, "workers": set(), "kernel_isas": set()}
    progress = Progress(skipped + len(todo), skipped, progress_stream)
    where = ("shard %d/%d, " % shard_of) if shard_of else ""
    log("batch: %s%d styles, %d already done, %d to make -> %s" % (where, len(styles), skipped, len(todo), spec.out))

    def on_record(rec):
        manifest.append(rec)
        summary["done"] += 1
        summary["workers"].add(rec["worker"])
        summary["kernel_isas"].add(rec["kernel_isa"])
        if rec.get("worker_deaths") or rec.get("attempts", 1) > 1:
            summary["retried"].append(rec["name"])
        progress.update(True)

    def on_failure(fail):
        summary["failed"].append(fail)
        progress.update(False, force=True)

    t0 = time.perf_counter()
    try:
        if todo:
            if scheduler:
                run_dask(todo, job, scheduler, retries, on_record, on_failure, log=log)
            else:
                if not workers:
                    workers = max(1, os.cpu_count() or 1)
                os.environ.setdefault("OMP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // workers)))
                run_local(todo, job, workers, retries, on_record, on_failure)
    finally:
        progress.end()
        manifest.close()
        summary["seconds"] = time.perf_counter() - t0
        summary["workers"] = sorted(summary["workers"])
        summary["kernel_isas"] = sorted(summary["kernel_isas"])
    return summary


def print_summary(summary: dict, log=print):
    """The end of a run: done / skipped (already in the manifest) / failed, the rate, every failure's error."""
    s = summary
    rate = s["done"] / s["seconds"] if s["seconds"] > 0 else 0.0
    workers = len(s["workers"])
    log("batch: summary: %d styles: %d done, %d skipped, %d failed in %.1f s%s%s" % (
        s["total"], s["done"], s["skipped"], len(s["failed"]), s["seconds"],
        " (%.2f styles/s, %.2f per worker over %d workers)" % (rate, rate / workers, workers) if workers else "",
        ("; retried after a failure: " + ", ".join(s["retried"])) if s["retried"] else ""))
    if len(s.get("kernel_isas", ())) > 1:
        log("batch: WARNING: workers ran different kernel sets (%s), whose hair differs in the last bits; set "
            "\"kernels\" in the spec (e.g. \"x86-64-v2\") for the same bytes everywhere" % ", ".join(s["kernel_isas"]))
    for f in s["failed"]:
        log("batch: FAILED %s: %s" % (f["name"], f["error"]))
    log("batch: manifest %s" % s["manifest"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="perm batch", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("spec", nargs="?", help="the batch spec (JSON); flags below override its keys")
    ap.add_argument("--out", help="output folder (the spec's 'out')")
    ap.add_argument("--seeds", help="'A-B', '1,5,9' (the spec's 'seeds')")
    ap.add_argument("--roots", type=int)
    ap.add_argument("--points", type=int)
    ap.add_argument("--truncation", type=float)
    ap.add_argument("--format", help="|".join(FORMATS))
    ap.add_argument("--outputs", help="comma list of " + ", ".join(OUTPUTS))
    ap.add_argument("--model", help="model file (default: the shipped one)")
    ap.add_argument("--head", help="head folder (default: assets/head)")
    ap.add_argument("--scheduler", default="", help="a Dask scheduler, tcp://HOST:8786 (default: a local pool)")
    ap.add_argument("--workers", type=int, default=0, help="local processes (default: one per core)")
    ap.add_argument("--shard", help="I/N: run only shard I of N (default: from SLURM_ARRAY_TASK_ID/_COUNT)")
    ap.add_argument("--retries", type=int, default=2, help="reruns of a style that raised (default 2)")
    ap.add_argument("--limit", type=int, default=0, help="make at most this many styles, then stop")
    try:
        a = ap.parse_args(argv)
    except SystemExit as e:
        return 2 if e.code else 0

    def log(msg):
        print(msg, flush=True)

    try:
        overrides = {k: getattr(a, k) for k in ("out", "seeds", "roots", "points", "truncation", "format",
                                                "outputs", "model", "head")}
        for k in ("out", "model", "head"):
            if overrides[k]:
                overrides[k] = os.path.abspath(overrides[k])
        if not a.spec and not (a.seeds and a.out):
            raise SpecError("give a spec file, or --seeds and --out")
        spec = load_spec(a.spec, overrides)
        shard_of = parse_shard(a.shard) if a.shard else shard_from_env()
        if a.workers < 0 or a.retries < 0 or a.limit < 0:
            raise SpecError("--workers, --retries and --limit: expected non-negative integers")
        summary = run(spec, scheduler=a.scheduler, workers=a.workers, retries=a.retries, shard_of=shard_of,
                      limit=a.limit, log=log)
    except SpecError as err:
        print("perm batch: %s" % err, file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\nperm batch: interrupted; finished styles are in the manifest, a re-run makes the rest",
              file=sys.stderr)
        return 130
    print_summary(summary, log)
    return 1 if summary["failed"] else 0


if __name__ == "__main__":
    # Run the package's module, not this __main__ copy: Dask and the process pool then ship run_style by
    # reference (perm.batch.run_style, imported on the worker with its once-per-process model cache).
    from perm import batch as _batch
    sys.exit(_batch.main())
