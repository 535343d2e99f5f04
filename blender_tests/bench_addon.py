"""Add-on benchmark in Blender (not a test): prints the three figures of issue 6.

    PERM_PYTHONPATH=build/python blender -b --factory-startup -P blender_tests/bench_addon.py [-- --repeat 5]

1. β-slider update at 10k strands, end to end (set_params -> model -> positions in Blender), target <= 100 ms
2. θ-slider update at 10k strands, target <= 200 ms (and, no target, a new Seed θ: θ and β rule draws)
3. creating 100k strands x 100 points: the Curves writer alone, and Add Perm Hair end to end
   (target <= 2 s on 4.3, <= 6 s on 3.4)
5. keyframed interpolation playback at 10k strands (frame_set per frame, theta / beta / both moving), target
   >= 10 frames/s, and the depsgraph update after a hair write with Deform Curves on Surface on and off
4. a user's head (issue 24): registering a 50k-triangle head (target <= 10 s on 2 cores), the generation
   overhead on it at 10k roots over our head's (target <= 30 ms), the beta slider there (within 10 % of ours)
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


def bench_user_head(repeat):
    """Section 4: a turned, widened copy of our head at ~50k triangles (subdivided, then decimated), registered
    into an empty cache."""
    import tempfile
    import perm
    from perm_hair import api
    from perm_hair.core import heads
    os.environ["XDG_CACHE_HOME"] = tempfile.mkdtemp(prefix="perm_bench_cache_")
    heads._heads.clear()
    h = perm.default_head()
    V = np.asarray(h.vertices, np.float64).reshape(-1, 3)
    F = np.asarray(h.faces, np.int64).reshape(-1, 3)
    a = np.radians(20.0)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    me = bpy.data.meshes.new("Bench Head")
    me.from_pydata(((V * [1.08, 1.0, 1.0]) @ R.T).tolist(), [], F.tolist())
    user = bpy.data.objects.new("Bench Head", me)
    bpy.context.scene.collection.objects.link(user)
    bpy.context.view_layer.objects.active = user
    sub = user.modifiers.new("sub", "SUBSURF")
    sub.subdivision_type, sub.levels = "SIMPLE", 1
    bpy.ops.object.modifier_apply(modifier="sub")
    me.calc_loop_triangles()
    dec = user.modifiers.new("dec", "DECIMATE")
    dec.ratio = min(1.0, 50000 / max(len(me.loop_triangles), 1))
    bpy.ops.object.modifier_apply(modifier="dec")
    me.calc_loop_triangles()
    t0 = time.perf_counter()
    hair = api.generate(roots=10000, points=32, surface=user)
    t_reg_and_add = 1000 * (time.perf_counter() - t0)
    t0 = time.perf_counter()
    api.generate(roots=10000, points=32, surface=user)  # registered: from the memory cache
    t_add = 1000 * (time.perf_counter() - t0)
    print("bench: %-48s %8.1f ms (target <= 10000 ms)   %d triangles (add hair again: %.0f ms)" % (
        "register a 50k-triangle user head", t_reg_and_add - t_add, len(me.loop_triangles), t_add))
    # The same hairstyle (default seeds, no slider moved) on our head, so the two differ only by the head; the
    # steps alternate, so both see the same machine.
    ref = api.generate(roots=10000, points=32, name="ours, same style")
    state = {"b": 0.0}

    def beta_step_on(obj):
        state["b"] += 0.1
        return api.set_params(obj, beta_sliders=[state["b"]])

    steps = {"user": [], "ours": []}
    for i in range(2 * repeat + 2):
        for k, obj in (("user", hair), ("ours", ref))[::1 if i % 2 else -1]:
            t0 = time.perf_counter()
            beta_step_on(obj)
            if i >= 2:
                steps[k].append(1000 * (time.perf_counter() - t0))
    ms_user, ms_ours = statistics.median(steps["user"]), statistics.median(steps["ours"])
    r = beta_step_on(hair)
    bpy.data.objects.remove(ref)
    # The engine's generate on each head with the same latents and a new beta each call (full residual stage):
    # the difference is the user head's mapping of the roots and carrying of the strands.
    from perm_hair import hair as hair_mod
    from perm_hair.core import engine
    params = hair_mod.get_params(hair)
    theta, beta, _ = hair_mod.get_latents(hair)
    engines = {"user": engine.HairEngine(heads.get(user["perm_head_key"])), "ours": engine.HairEngine(heads.ours())}
    times = {"user": [], "ours": []}
    for i in range(2 * repeat + 2):
        for j, (k, eng) in enumerate(engines.items()):
            b = beta + np.float32(0.01 * (2 * i + j + 1))  # never a cached residual
            t0 = time.perf_counter()
            eng.generate(params, theta, b)
            if i >= 2:
                times[k].append(1000 * (time.perf_counter() - t0))
    gen_user, gen_ours = statistics.median(times["user"]), statistics.median(times["ours"])
    print("bench: %-48s %8.1f ms (target <= 30 ms)   generate %.1f vs %.1f ms" % (
        "generation overhead on a user head, 10k roots", gen_user - gen_ours, gen_user, gen_ours))
    print("bench: %-48s %8.1f ms (ours %.1f ms: %+.0f %%, target <= +10 %%)   model %.1f ms, post %.1f ms" % (
        "beta-slider update on a user head, 10k x 32", ms_user, ms_ours, 100 * (ms_user / ms_ours - 1),
        r.ms["model"], r.ms["post"]))


def bench_playback(repeat):
    from perm_hair import api, curves
    a = api.generate(seed_theta=1, seed_beta=2, roots=10000, points=32, name="play a")
    b = api.generate(seed_theta=5, seed_beta=7, roots=10000, points=32, name="play b")
    sc = bpy.context.scene
    for mode in ("theta", "beta", "both"):
        m = api.interpolate_keyframed(a, b, 24, mode=mode)
        times = []
        for f in range(sc.frame_start, sc.frame_start + 25):
            t0 = time.perf_counter()
            sc.frame_set(f)
            times.append(1000 * (time.perf_counter() - t0))
        ms = statistics.median(times)
        print("bench: %-48s %8.1f ms (%.1f frames/s, target >= 10)" % (
            "interpolation playback (%s), 10k x 32" % mode, ms, 1000 / ms))
        if mode == "both":
            for on in (True, False):
                curves.set_follow(m, on)
                bpy.context.view_layer.update()
                times = []
                for _ in range(max(3, repeat)):
                    curves.set_positions(m, curves.get_positions(m))
                    t0 = time.perf_counter()
                    bpy.context.view_layer.update()
                    times.append(1000 * (time.perf_counter() - t0))
                print("bench: %-48s %8.1f ms (no target)" % (
                    "depsgraph update, Deform Curves on Surface %s" % ("on" if on else "off"), statistics.median(times)))
        bpy.data.objects.remove(m)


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
    bench_user_head(repeat)
    bench_playback(repeat)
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
