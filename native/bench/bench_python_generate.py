"""The model through Python, quiet and under a competing load: per-call ms (median), the binding's own share and
the minor page faults per call (pages reused from call to call show as ~0).

    OMP_WAIT_POLICY=... PYTHONPATH=build/python python3 native/bench/bench_python_generate.py \
        [--model FILE] [--roots 10000,100000] [--reps 7] [--load 0,2] [--calls generate,generate_points]

--load N starts N busy processes (one pure-Python loop each) for the loaded runs; 0 is quiet. Each case times
two patterns: "decode" (the same latents every call: the cached networks, then the decode of every strand)
and "beta" (β changes every call: D runs too, a Curl-slider drag). generate keeps each result until the next
call returns (as `out = model.generate(...)` in a loop does); generate_points writes a fresh array per call.
--copy-strands adds a numpy copy of the strands (numpy's allocator faults far fewer pages than the old
binding's vector copy did). --cli PERM also times one-shot `perm generate` processes (wall ms, the child's
page faults), with passive waits and with libgomp's default spinning.
Prints one line per case; the figures go into docs/MODEL.md ("Speed").
"""
import argparse
import multiprocessing as mp
import os
import resource
import statistics
import sys
import time

import numpy as np

import perm


def _spin():
    while True:
        pass


def _case(model, roots, reps, pattern, call, points, copy_strands):
    theta, beta = model.sample(seed=4)
    beta2 = model.sample(seed=5)[1]
    keep = None
    ms, faults, total, stages, output = [], [], [], [], []
    for i in range(reps + 1):  # the first call warms the caches and the buffers; not counted
        b = beta2 if (pattern == "beta" and i % 2) else beta
        f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        t0 = time.perf_counter()
        if call == "generate":
            out = model.generate(theta, b, roots)
            if copy_strands:
                np.array(out.strands.points, copy=True)
            keep = out  # held until the next call has returned
        else:
            out, _ = model.generate_points(theta, b, roots, points)
            keep = out
        dt = 1000 * (time.perf_counter() - t0)
        f1 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        if i == 0:
            continue
        t = model.last_timings()
        ms.append(dt)
        faults.append(f1 - f0)
        total.append(t.get("total", float("nan")))
        output.append(t.get("output", 0.0))
        stages.append(sum(v for k, v in t.items() if k not in ("total", "output")))
    del keep
    return (statistics.median(ms), min(ms), max(ms), statistics.median(total), statistics.median(stages),
            statistics.median(output), statistics.median(faults))


def _cli_case(cli, model_path, n, reps, env):
    """One-shot `perm generate` runs: wall ms and the child's minor page faults, medians of reps."""
    import subprocess
    import tempfile
    ms, faults = [], []
    with tempfile.TemporaryDirectory() as d:
        for i in range(reps):
            f0 = resource.getrusage(resource.RUSAGE_CHILDREN).ru_minflt
            t0 = time.perf_counter()
            subprocess.run([cli, "generate", model_path, "--out", os.path.join(d, "h.data"), "--roots", str(n),
                            "--seed", str(4 + i % 2), "--head", os.path.join(perm.assets_dir(), "head")],
                           env=env, check=True, stdout=subprocess.DEVNULL)
            ms.append(1000 * (time.perf_counter() - t0))
            faults.append(resource.getrusage(resource.RUSAGE_CHILDREN).ru_minflt - f0)
    return statistics.median(ms), min(ms), max(ms), statistics.median(faults)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=perm.default_model_path())
    ap.add_argument("--roots", default="10000,100000")
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--load", default="0,2", help="busy processes per run, comma-separated (0 = quiet)")
    ap.add_argument("--calls", default="generate,generate_points")
    ap.add_argument("--patterns", default="decode,beta")
    ap.add_argument("--points", type=int, default=100, help="points per strand of generate_points")
    ap.add_argument("--copy-strands", action="store_true", help="add a deep copy of generate's strands")
    ap.add_argument("--cli", help="also time one-shot `CLI generate` runs (the perm executable)")
    ap.add_argument("--cli-wait", default="passive,spin",
                    help="the CLI's waits: passive (OMP_WAIT_POLICY unset: the CLI sets it), spin (GOMP_SPINCOUNT "
                         "300000: libgomp's default spinning, as before the CLI set it)")
    a = ap.parse_args(argv)
    if not a.model or not os.path.isfile(a.model):
        ap.error("--model: no model file (%r)" % a.model)
    if a.reps < 1:
        ap.error("--reps must be at least 1")
    try:
        sizes = [int(x) for x in a.roots.split(",")]
        loads = [int(x) for x in a.load.split(",")]
    except ValueError:
        ap.error("--roots and --load take comma-separated integers")
    if any(n < 1 for n in sizes) or any(n < 0 for n in loads):
        ap.error("--roots must be positive and --load non-negative")
    calls = [c for c in a.calls.split(",") if c and c != "none"]  # "none": the CLI runs only
    patterns = a.patterns.split(",")
    if set(calls) - {"generate", "generate_points"} or set(patterns) - {"decode", "beta"}:
        ap.error("--calls: generate, generate_points; --patterns: decode, beta")
    info = perm.system_info()
    model = perm.Model.load(a.model)
    head = perm.default_head()
    print("perm %s, %s kernels, %d threads, OpenMP spin count %d, load average %s" % (
        perm.__version__, info["kernel_isa"], info["max_threads"], info.get("omp_spin_count", -1),
        " ".join("%.2f" % x for x in os.getloadavg())))
    print("%-6s %-15s %-7s %7s | %8s %8s %8s | %8s %8s %8s | %9s" % (
        "load", "call", "pattern", "roots", "median", "min", "max", "total", "stages", "output", "minflt"))
    results = {}
    for load in loads:
        busy = [mp.Process(target=_spin, daemon=True) for _ in range(load)]
        for p in busy:
            p.start()
        try:
            time.sleep(0.5 if load else 0.0)
            for n in sizes:
                roots = np.ascontiguousarray(head.sample_roots(n, 7)[0], np.float32)
                for call in calls:
                    for pattern in patterns:
                        r = _case(model, roots, a.reps, pattern, call, a.points, a.copy_strands)
                        results[(load, call, pattern, n)] = r
                        print("%-6s %-15s %-7s %7d | %8.1f %8.1f %8.1f | %8.1f %8.1f %8.1f | %9.0f" % (
                            "busy%d" % load if load else "quiet", call, pattern, n, *r), flush=True)
                getattr(model, "release_buffers", lambda: None)()  # (absent from builds before the pool)
                for wait in (a.cli_wait.split(",") if a.cli else []):
                    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
                    if wait == "spin":  # libgomp's default spin count; a set policy keeps the CLI as it is
                        env.update(OMP_WAIT_POLICY="PASSIVE", GOMP_SPINCOUNT="300000")
                    r = _cli_case(a.cli, a.model, n, a.reps, env)
                    results[(load, "cli-" + wait, "oneshot", n)] = r
                    print("%-6s %-15s %-7s %7d | %8.1f %8.1f %8.1f | %8s %8s %8s | %9.0f" % (
                        "busy%d" % load if load else "quiet", "cli-" + wait, "oneshot", n, *r[:3], "-", "-", "-",
                        r[3]), flush=True)
        finally:
            for p in busy:
                p.terminate()
            for p in busy:
                p.join()
    if 0 in loads:
        for load in (x for x in loads if x):
            for (l, call, pattern, n), r in sorted(results.items()):
                if l == load and (0, call, pattern, n) in results:
                    q = results[(0, call, pattern, n)][0]
                    print("busy%d / quiet  %-15s %-7s %7d: %.2fx" % (load, call, pattern, n, r[0] / q))
    print("load average after: %s" % " ".join("%.2f" % x for x in os.getloadavg()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
