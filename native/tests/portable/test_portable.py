"""The module runs on CPUs without AVX-512 and without AVX (issue: a zip that runs on the users' machines).

smoke.py runs natively and under qemu-x86_64 (Debian's qemu-user, TCG: it executes what the named CPU has
and raises SIGILL on anything newer) as a Haswell (AVX2+FMA, no AVX-512) and a Nehalem (SSE4.2, no AVX).
Each run must pick the kernel set of its CPU, finish, and give the native run's hair within 1e-4 m.
"""
import json
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
SMOKE = os.path.join(HERE, "smoke.py")
QEMU = shutil.which("qemu-x86_64")
TOLERANCE_M = 1e-4

# CPU models of qemu and the kernel set each must select.
CPUS = [("Haswell", "x86-64-v3"), ("Nehalem", "x86-64-v2")]


def _run(out_dir, prefix=()):
    env = dict(os.environ, OMP_NUM_THREADS="2")
    env.pop("PERM_ISA", None)
    cmd = list(prefix) + [sys.executable, SMOKE, str(out_dir)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    # qemu prints a warning per CPUID feature TCG lacks; keep the rest for the failure message.
    err = "\n".join(l for l in r.stderr.splitlines() if "TCG doesn't support requested feature" not in l)
    assert r.returncode == 0, "%s exited %d (%s)\nstdout:\n%s\nstderr:\n%s" % (
        " ".join(cmd), r.returncode, "SIGILL: an instruction this CPU lacks" if r.returncode in (-4, 132) else "",
        r.stdout[-2000:], err[-4000:])
    with open(os.path.join(out_dir, "info.json")) as f:
        return json.load(f)


@pytest.fixture(scope="module")
def native(tmp_path_factory):
    d = tmp_path_factory.mktemp("native")
    info = _run(d)
    return d, info


def test_the_native_run_uses_the_best_kernel_set_of_this_cpu(native):
    _, info = native
    assert info["build_arch"] == "portable", "the tests must run the portable build, got %r" % info["build_arch"]
    assert info["kernel_isa"] == info["kernel_isas"][0]


@pytest.mark.parametrize("cpu,isa", CPUS)
def test_an_older_cpu_runs_the_smoke_path_with_its_own_kernels_and_the_same_hair(native, tmp_path, cpu, isa):
    assert QEMU, "qemu-x86_64 is missing: native/scripts/install_deps.sh installs qemu-user"
    ref_dir, _ = native
    info = _run(tmp_path, [QEMU, "-cpu", cpu])
    assert info["kernel_isa"] == isa, "under qemu %s the module chose %s" % (cpu, info["kernel_isa"])
    if cpu == "Nehalem":
        assert "avx" not in info["cpu_features"]
    for name in ("points.npy", "decoded.npy"):
        ref = np.load(os.path.join(ref_dir, name))
        got = np.load(os.path.join(tmp_path, name))
        assert got.shape == ref.shape, "%s: %s on %s against %s natively" % (name, got.shape, cpu, ref.shape)
        err = float(np.abs(got - ref).max())
        assert err <= TOLERANCE_M, "%s on %s differs from the native run by %.3g m (limit %g)" % (
            name, cpu, err, TOLERANCE_M)
    assert os.path.getsize(os.path.join(tmp_path, "hair.data")) == os.path.getsize(os.path.join(ref_dir, "hair.data"))


# FFTW (linked statically) carries its own SIMD codelets, which it runs only after its own CPUID check (Debian
# builds it for any amd64): static functions named like n1fv_16, t2bv_10, hc2cfdftv_8.
FFTW_CODELET = re.compile(r"^(hc2c[bf]dftv|[ntq][123][bfs]u?v)_\d+$")


def test_no_avx_instruction_runs_outside_the_kernel_sets():
    """In the (unstripped) perm CLI, every instruction on ymm/zmm registers belongs to a function of the AVX2 or
    AVX-512 kernel sets (or to FFTW's codelets), so the baseline code paths run on any x86-64-v2 CPU."""
    cli = os.environ.get("PERM_CLI")
    assert cli and os.path.isfile(cli), "PERM_CLI must name the built perm tool"
    objdump = shutil.which("objdump")
    assert objdump, "objdump is missing (binutils)"
    text = subprocess.run([objdump, "-d", "--no-show-raw-insn", cli], check=True, capture_output=True,
                          text=True).stdout
    fn, offenders, wide = None, {}, 0
    for line in text.splitlines():
        if line.endswith(">:") and " <" in line:
            fn = line.split(" <", 1)[1][:-2]
            continue
        if "%ymm" in line or "%zmm" in line:
            wide += 1
            isa = "x86_64_v4" if "%zmm" in line else None
            own = ("x86_64_v4" in (fn or "")) if isa else ("x86_64_v3" in (fn or "") or "x86_64_v4" in (fn or ""))
            if not own and not FFTW_CODELET.match(fn or ""):
                offenders[fn] = offenders.get(fn, 0) + 1
    assert wide > 0, "no AVX instruction at all: the AVX2/AVX-512 kernel sets are missing from the build"
    assert not offenders, "AVX/AVX-512 instructions outside the kernel sets: %s" % sorted(offenders.items())[:10]
