"""Add-on benchmark in Blender (not a test): prints the three figures of issue 6.

    PERM_PYTHONPATH=build/python blender -b --factory-startup -P blender_tests/bench_addon.py [-- --repeat 5]

1. β-slider update at 10k strands, end to end (set_params -> model -> positions in Blender), target <= 100 ms
2. θ-slider update at 10k strands, target <= 200 ms (and, no target, a new Seed θ: θ and β rule draws)
3. creating 100k strands x 100 points: the Curves writer alone, and Add Perm Hair end to end
   (target <= 2 s on 4.3, <= 6 s on 3.4)
Medians over --repeat runs after one warm-up; the model's stage timings are printed beside them.
"""
import os
import statistics
import sys
import time

here = os.path.dirname(os.path.abspath(__file__))
repo = os.path.dirname(here)
for p in (os.environ.get("PERM_PYTHONPATH", os.path.join(repo, "build", "python")), os.path.join(repo, "addon")):
    if p not in sys.path:
        sys.path.insert(0, p)

import bpy  # noqa: E402
import numpy as np  # noqa: E402


def median_ms(fn, repeat):
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(1000 * (time.perf_counter() - t0))
    return statistics.median(times), times


def main():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    repeat = int(argv[argv.index("--repeat") + 1]) if "--repeat" in argv else 5
    import perm_hair
    perm_hair.register()
    from perm_hair import api, curves
    from perm_hair.core import model
    bpy.ops.wm.read_factory_settings(use_empty=True)
    entry = model.get_model("")
    print("bench: Blender %s, model %s, threads %s" % (bpy.app.version_string, entry.name,
          os.environ.get("OMP_NUM_THREADS", "default")))
    obj = api.generate(roots=10000, points=32)
    state = {"b": 0.0, "t": 0.0}

    def beta_step():
        state["b"] += 0.1
        return api.set_params(obj, beta_sliders=[state["b"]])

    def theta_step():
        state["t"] += 0.1
        return api.set_params(obj, theta_sliders=[state["t"]])

    for label, fn, target in (("beta-slider update, 10k strands x 32 points", beta_step, 100),
                              ("theta-slider update, 10k strands x 32 points", theta_step, 200)):
        ms, _ = median_ms(fn, repeat)
        r = fn()
        print("bench: %-48s %8.1f ms (target <= %d ms)   model %.1f ms, post %.1f ms, stages %s" % (
            label, ms, target, r.ms["model"], r.ms["post"],
            {k: round(v, 1) for k, v in (r.timings or {}).items()}))
    # A new Seed θ: θ's rejection draws, then (the β rule) β redrawn for that haircut; uncached seeds.
    seeds = iter(range(1000, 1000 + 10 * (repeat + 2)))
    ms, _ = median_ms(lambda: api.set_params(obj, seed_theta=next(seeds)), repeat)
    print("bench: %-48s %8.1f ms (no target; beta rule %s)" % (
        "new Seed theta, 10k strands x 32 points", ms, "on" if entry.beta_rule else "off"))
    rng = np.random.default_rng(0)
    n, P = 100000, 100
    pts = (rng.normal(size=(n * P, 3)) * 0.1).astype(np.float32)
    sizes = np.full(n, P, np.int32)
    target = 2000 if bpy.app.version >= (4, 0, 0) else 6000
    t0 = time.perf_counter()
    c = curves.make_curves("bench", pts, sizes)
    t_writer = 1000 * (time.perf_counter() - t0)
    bpy.data.objects.remove(c)
    print("bench: %-48s %8.1f ms (target <= %d ms)" % ("create 100k x 100 Curves (writer)", t_writer, target))
    t0 = time.perf_counter()
    api.generate(roots=100000, points=100, name="big")
    t_full = 1000 * (time.perf_counter() - t0)
    print("bench: %-48s %8.1f ms (target <= %d ms)" % ("Add Perm Hair 100k x 100 end to end", t_full, target))


main()
