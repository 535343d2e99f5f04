"""Perm Hair: the native Perm hair model (He et al., ICLR 2025) on the CPU.

Everything heavy lives in the C++ extension ``perm._perm``; this package arranges it and adds small
Python conveniences. Arrays are float32 and C-contiguous; frames and units are stated per function
(ours: metres, +Z up, face toward -Y).

What the top level holds (the rule; tests/python/test_api.py checks it):
  * the model: perm.Model (its result type perm.PermOutput) and the shipped assets it starts from:
    perm.assets_dir, perm.default_head, perm.default_codec, perm.default_model_path;
  * the data types every area takes or returns: perm.Strands, perm.Head, perm.UserHead, perm.StrandCodec,
    perm.Camera (the same objects as in their areas: perm.hair.Strands is perm.Strands);
  * the build and CPU queries perm.system_info and perm.set_kernel_isa, and perm.__version__;
  * one submodule per C++ area (native/src/<area>), holding everything else: perm.hair, perm.io, perm.codec,
    perm.scalp, perm.groom, perm.fit, perm.train (perm/_areas.py lists their names), plus the pure-Python
    perm.model, perm.params, perm.convert and perm.batch (imported on use).
A new binding goes into its area only; a name joins the top level only by this rule.
"""
import os as _os

# OpenMP threads that wait passively: inside Blender (its own threads) and on shared machines, spinning
# barriers of preempted threads cost 10x on small models; idle speed is the same. libgomp reads this when
# the extension loads, so it must be set before the import below (an explicit setting wins).
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def _quota_cpus():
    """CPUs of this process's cgroup v2 quota (cpu.max, rounded up), 0 without one (as perm.usable_cpus)."""
    try:
        with open("/proc/self/cgroup") as f:
            path = next((ln[3:].strip() for ln in f if ln.startswith("0::")), None)
        if path is None:
            return 0
        with open("/sys/fs/cgroup" + path + "/cpu.max") as f:
            quota, period = f.read().split()[:2]
        return 0 if quota == "max" else max(1, -(-int(quota) // int(period)))
    except (OSError, ValueError, StopIteration, ZeroDivisionError):
        return 0


# libgomp starts one thread per CPU of the affinity mask, not fewer for a container's CPU quota: more threads
# than CPUs, each preempted in turn at every barrier. Read at load, like the wait policy.
if "OMP_NUM_THREADS" not in _os.environ and hasattr(_os, "sched_getaffinity"):
    _q = _quota_cpus()
    if 0 < _q < len(_os.sched_getaffinity(0)):
        _os.environ["OMP_NUM_THREADS"] = str(_q)

from . import _perm  # noqa: E402
from ._perm import __version__, PermOutput, system_info, set_kernel_isa  # noqa: F401,E402
from ._perm import Strands, Head, UserHead, StrandCodec, Camera  # noqa: F401,E402
from . import hair, io, codec, scalp, groom, fit, train  # noqa: F401,E402
# One public model class: perm.Model. The native class it wraps stays reachable as perm._perm.PermModel (and
# Model.native) for code that needs the bare binding.
from .model import Model, assets_dir, default_head, default_codec, default_model_path  # noqa: F401,E402

__all__ = ["Model", "PermOutput", "assets_dir", "default_head", "default_codec", "default_model_path",
           "Strands", "Head", "UserHead", "StrandCodec", "Camera", "system_info", "set_kernel_isa",
           "hair", "io", "codec", "scalp", "groom", "fit", "train", "model"]
