"""Contact sheets of Perm hairstyles rendered with Cycles (the pictures of docs/MODEL_CARD.md):

    blender -b --factory-startup -P addon/tools/contact_sheet.py -- --kind random --out docs/images/samples.png \
        [--model FILE] [--cell 256] [--samples 16] [--supersample 1] [--roots 10000] [--columns 6] [--first-seed 0]

--supersample N renders each cell at N x its size and averages N x N pixels into one: N² x the samples per
pixel (Debian's Blender has no denoiser), for N² x the render time.

Kinds (each cell is one render of our head with its Perm hair, same camera and lights):
  random    two rows of independent θ/β draws (seed s gives θ seed s, β seed 1000 + s): ψ = 0.7, then ψ = 1.0
  interp    row 1: θ-only interpolation a -> b (β of a kept), row 2: β-only interpolation (θ of a kept)
  transfer  per row: a target, the curliest of the first 32 samples (the β donor), the target with the
            donor's β (θ kept: the same haircut with the donor's curls)
  grooms    the same for the groom engine the model learnt from: two rows of held-out styles (held_out_seed(i)),
            grown at the model cells' roots and drawn the same way (what the random sheet should look like)
  grooms_interp    the same for the groom engine (addon/tools/style_mix.py; a: the straightest long style of the
            first 32 held-out ones, b: the curliest): row 1 the haircut's parameters a -> b (a's curls kept), row 2
            the curls' parameters (a's haircut kept)
  grooms_transfer  per row: a held-out style, the curliest of the first 32 (the donor), the style with the
            donor's local parameters (curl type, radius, period, frizz, clumps: the engine's own curl transfer)
  heads     one hairstyle (θ seed --first-seed at ψ 0.7) on six heads: ours, ours scaled 1.2 and turned, a child's
            (smaller, rounder), a wide one, ours remeshed (voxel remesh: other topology), Blender's Suzanne
The sheet is a PNG grid with thin gaps; --json writes which latents each cell shows.
"""
import json
import os
import sys
import tempfile

here = os.path.dirname(os.path.abspath(__file__))
repo = os.path.dirname(os.path.dirname(here))
for p in (os.environ.get("PERM_PYTHONPATH", os.path.join(repo, "build", "python")), os.path.join(repo, "addon"), here):
    if p not in sys.path:
        sys.path.insert(0, p)

import bpy  # noqa: E402
import numpy as np  # noqa: E402

argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []


def arg(name, default, cast=str):
    return cast(argv[argv.index(name) + 1]) if name in argv else default


KIND = arg("--kind", "random")
OUT = os.path.abspath(arg("--out", os.path.join(repo, "docs", "images", "perm_%s.png" % KIND)))
MODEL = arg("--model", "")
CELL = arg("--cell", 256, int)
SAMPLES = arg("--samples", 16, int)
SUPER = arg("--supersample", 1, int)
ROOTS = arg("--roots", 10000, int)
COLS = arg("--columns", 6, int)
FIRST = arg("--first-seed", 0, int)
GAP = 4
KINDS = ("random", "interp", "transfer", "heads", "grooms", "grooms_interp", "grooms_transfer")
if KIND not in KINDS:
    sys.exit("contact_sheet: --kind must be one of %s (got %r)" % (", ".join(KINDS), KIND))
if not (64 <= CELL <= 1024 and 1 <= SAMPLES <= 4096 and 1000 <= ROOTS <= 100000 and 2 <= COLS <= 12
        and 1 <= SUPER <= 4):
    sys.exit("contact_sheet: --cell 64..1024, --samples 1..4096, --roots 1000..100000, --columns 2..12, "
             "--supersample 1..4")

import perm_hair  # noqa: E402
from perm_hair import api, hair  # noqa: E402
from perm_hair.core.model import get_model  # noqa: E402
from perm_hair.core.params import HairParams  # noqa: E402


HEADS = ("ours", "scaled", "child", "wide", "remeshed", "suzanne")


def make_head(kind):
    """A head mesh object for the heads sheet (None: ours, imported by hair.create), centred where ours is."""
    import perm
    if kind == "ours":
        return None
    if kind == "suzanne":
        bpy.ops.mesh.primitive_monkey_add(size=0.25)
        obj = bpy.context.view_layer.objects.active
        mod = obj.modifiers.new("smooth", "SUBSURF")
        mod.levels = 2
        bpy.ops.object.modifier_apply(modifier="smooth")
        for poly in obj.data.polygons:
            poly.use_smooth = True
        return obj
    h = perm.default_head()
    V = np.asarray(h.vertices, np.float64).reshape(-1, 3)
    F = np.asarray(h.faces, np.int64).reshape(-1, 3)
    c = 0.5 * (V.min(0) + V.max(0))
    if kind == "scaled":
        a = np.radians(-20.0)
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        V = c + ((V - c) @ R.T) * 1.2
    elif kind == "child":
        V = c + (V - c) * [0.86, 0.84, 0.78]
    elif kind == "wide":
        V = c + (V - c) * [1.22, 1.0, 0.96]
    me = bpy.data.meshes.new(kind)
    me.from_pydata(V.tolist(), [], F.tolist())
    obj = bpy.data.objects.new(kind.capitalize() + " head", me)
    bpy.context.scene.collection.objects.link(obj)
    if kind == "remeshed":
        bpy.context.view_layer.objects.active = obj
        mod = obj.modifiers.new("remesh", "REMESH")
        mod.mode, mod.voxel_size = "VOXEL", 0.004
        bpy.ops.object.modifier_apply(modifier="remesh")
    for poly in obj.data.polygons:
        poly.use_smooth = True
    return obj


RADIUS = 0.00012  # strand radius (m) of every cell, model's and engine's


def groom_file(style_json, path, count=None):
    """The groom engine's style grown on our head at the model cells' roots (ROOTS, or `count`; root seed 0;
    32 points), written as a .data hair file; bald roots (1 mm stubs) are left out. Returns the points."""
    import perm
    from perm_hair.core import engine as core_engine
    roots, normals = core_engine.sample_roots(count or ROOTS, 0)
    env = perm.groom.GroomEnvironment(perm.default_head())
    strands, has_hair = env.grow(style_json, roots, normals, points=32)
    pts = np.asarray(strands.points, np.float32).reshape(len(roots), 32, 3)[np.asarray(has_hair) > 0]
    offsets = np.arange(0, 32 * len(pts) + 1, 32, dtype=np.int64)
    perm.io.write_hair(path, perm.Strands(np.ascontiguousarray(pts.reshape(-1, 3)), offsets))
    return pts


def render_cell(theta, beta, path, head_kind="ours"):
    """One Cycles still of a head with the hair of (θ, β), or of a groom style when theta is a style's JSON text
    (beta unused): float RGB [CELL, CELL, 3], top row first."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    perm_hair.register()
    if isinstance(theta, str):
        from perm_hair import scene
        from perm_hair.core.model import head_dir
        surface = scene.import_head(head_dir(), None)
        data = os.path.splitext(path)[0] + ".data"
        groom_file(theta, data)
        obj, _ = api.import_hair(data, surface=surface, radius=RADIUS)
        head_obj = surface
    else:
        p = HairParams(model_path=MODEL, roots=ROOTS, points=32, radius=RADIUS)
        surface = make_head(head_kind)
        obj = hair.create(p, surface=surface, theta=theta, beta=beta)
        head_obj = obj.parent
    skin = bpy.data.materials.new("skin")
    skin.use_nodes = True
    bsdf = skin.node_tree.nodes.get("Principled BSDF")
    if bsdf is not None:
        bsdf.inputs["Base Color"].default_value = (0.8, 0.6, 0.5, 1.0)
    head_obj.data.materials.append(skin)
    size = CELL * SUPER
    api.render(path, samples=SAMPLES, size=size)
    img = bpy.data.images.load(path)
    px = np.empty(img.size[0] * img.size[1] * 4, np.float32)
    img.pixels.foreach_get(px)
    bpy.data.images.remove(img)
    perm_hair.unregister()
    rgb = px.reshape(size, size, 4)[::-1, :, :3]  # Blender's pixel rows run bottom-up
    return rgb.reshape(CELL, SUPER, CELL, SUPER, 3).mean(axis=(1, 3))  # N x N blocks -> one pixel


def save_sheet(cells, rows, cols, path):
    H = rows * CELL + (rows + 1) * GAP
    W = cols * CELL + (cols + 1) * GAP
    sheet = np.ones((H, W, 4), np.float32)
    for i, c in enumerate(cells):
        if c is None:
            continue
        r, k = divmod(i, cols)
        y, x = GAP + r * (CELL + GAP), GAP + k * (CELL + GAP)
        sheet[y:y + CELL, x:x + CELL, :3] = c
    img = bpy.data.images.new("sheet", W, H, alpha=False)
    img.pixels.foreach_set(sheet[::-1].ravel())
    img.filepath_raw = path
    img.file_format = "PNG"
    img.save()


def strand_stats(pts):
    """(curl, length) of strands [N, P, 3]: arc length / chord averaged (1 = straight), the median arc length (m)."""
    if len(pts) == 0:
        return 1.0, 0.0
    arc = np.linalg.norm(np.diff(pts, axis=1), axis=2).sum(1)
    chord = np.linalg.norm(pts[:, -1] - pts[:, 0], axis=1)
    return float(np.mean(arc / np.maximum(chord, 1e-6))), float(np.median(arc))


def model_stats(model, theta, beta, roots):
    """strand_stats of the model's hair of (θ, β) at `roots`."""
    out = model.generate(theta, beta, roots, filter=True)
    return strand_stats(np.asarray(out.strands.points, np.float32).reshape(len(out.kept), -1, 3))


def transfer_pick(stats, rows):
    """(donor, targets) of a transfer sheet from {key: (curl, length)}: the curliest is the donor, the targets the
    `rows` straightest of the others long enough to hold a curl (12 cm; all others when none is): a buzz cut
    shows no transfer."""
    curls = [(c, k) for k, (c, _) in stats.items()]
    donor = max(curls)[1]
    others = [ck for ck in curls if ck[1] != donor]
    longs = [ck for ck in others if stats[ck[1]][1] >= 0.12] or others
    return donor, [k for _, k in sorted(longs)[:rows]]


def main():
    perm_hair.register()
    entry = get_model(MODEL)
    m = entry.model
    perm_hair.unregister()
    def lat(s, psi):
        """(θ, β) of sample s: β seed 1000 + s, drawn for that θ (the model's β rejection rule, if any)."""
        theta = np.asarray(m.sample_theta(s, truncation=psi), np.float32)
        return theta, np.asarray(m.sample_beta(1000 + s, theta), np.float32)

    jobs, info = [], []  # (theta, beta) per cell, None = empty
    if KIND == "random":
        rows = 2
        for psi in (0.7, 1.0):
            for k in range(COLS):
                jobs.append(lat(FIRST + k, psi))
                info.append({"theta_seed": FIRST + k, "beta_seed": 1000 + FIRST + k, "psi": psi})
    elif KIND == "interp":
        rows = 2
        (ta, ba), (tb, bb) = lat(FIRST, 0.7), lat(FIRST + 1, 0.7)
        for mode in ("theta", "beta"):
            for k in range(COLS):
                t = k / (COLS - 1)
                th = (1 - t) * ta + t * tb if mode == "theta" else ta
                be = (1 - t) * ba + t * bb if mode == "beta" else ba
                jobs.append((th.astype(np.float32), be.astype(np.float32)))
                info.append({"mode": mode, "t": t, "a": FIRST, "b": FIRST + 1, "psi": 0.7})
    elif KIND == "grooms":
        import perm
        rows = 2
        for k in range(rows * COLS):
            seed = perm.groom.held_out_seed(FIRST + k)
            jobs.append((perm.groom.sample_style(seed), None))
            info.append({"held_out_index": FIRST + k, "style_seed": seed})
    elif KIND == "grooms_interp":
        import perm
        from style_mix import mix_styles
        rows = 2
        # a: the straightest long style of the first 32 held-out ones, b: the curliest (as the transfer sheets
        # pick them), so that both rows change.
        styles = [perm.groom.sample_style(perm.groom.held_out_seed(i)) for i in range(FIRST, FIRST + 32)]
        with tempfile.TemporaryDirectory() as tmp:
            stats = {i: strand_stats(groom_file(st, os.path.join(tmp, "c.data"), 2000)) for i, st in enumerate(styles)}
        ib, (ia,) = transfer_pick(stats, 1)
        for part, mode in (("global", "haircut"), ("local", "curls")):
            for k in range(COLS):
                t = k / (COLS - 1)
                jobs.append((mix_styles(styles[ia], styles[ib], t, part), None))
                info.append({"mode": mode, "t": t, "a_held_out_index": FIRST + ia, "b_held_out_index": FIRST + ib})
    elif KIND == "grooms_transfer":
        import perm
        rows = 3
        styles = [perm.groom.sample_style(perm.groom.held_out_seed(i)) for i in range(FIRST, FIRST + 32)]
        with tempfile.TemporaryDirectory() as tmp:  # measured at 2 000 roots, as the model's transfer sheet
            stats = {i: strand_stats(groom_file(st, os.path.join(tmp, "c.data"), 2000)) for i, st in enumerate(styles)}
        donor, targets = transfer_pick(stats, rows)
        for i in targets:
            mixed = json.loads(styles[i])
            mixed["local"] = json.loads(styles[donor])["local"]
            jobs += [(styles[i], None), (styles[donor], None), (json.dumps(mixed), None)]
            info += [{"role": "target", "held_out_index": FIRST + i},
                     {"role": "donor", "held_out_index": FIRST + donor, "curl": stats[donor][0]},
                     {"role": "target haircut + donor local parameters", "held_out_index": FIRST + i,
                      "donor": FIRST + donor}]
    elif KIND == "heads":
        rows = 1
        th, be = lat(FIRST, 0.7)
        for kind in HEADS:
            jobs.append((th, be, kind))
            info.append({"head": kind, "theta_seed": FIRST, "beta_seed": 1000 + FIRST, "psi": 0.7})
    else:
        rows = 3
        from perm_hair.core import engine as core_engine
        roots, _ = core_engine.sample_roots(2000, 0)
        stats = {s: model_stats(m, *lat(s, 0.7), roots) for s in range(FIRST, FIRST + 32)}
        donor, targets = transfer_pick(stats, rows)
        _, donor_beta = lat(donor, 0.7)
        for s in targets:
            th, be = lat(s, 0.7)
            jobs += [(th, be), lat(donor, 0.7), (th, donor_beta)]
            info += [{"role": "target", "seed": s}, {"role": "donor", "seed": donor, "curl": stats[donor][0]},
                     {"role": "target theta + donor beta", "seed": s, "donor": donor}]
    cols = 3 if KIND in ("transfer", "grooms_transfer") else len(HEADS) if KIND == "heads" else COLS
    cells = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, job in enumerate(jobs):
            cells.append(render_cell(*job[:2], os.path.join(tmp, "cell_%02d.png" % i), *job[2:]))
            print("contact_sheet: %s cell %d/%d" % (KIND, i + 1, len(jobs)), flush=True)
    os.makedirs(os.path.dirname(OUT), exist_ok=True)
    save_sheet(cells, rows, cols, OUT)
    if "--json" in argv:
        with open(arg("--json", ""), "w") as f:
            json.dump({"kind": KIND, "model": os.path.basename(MODEL) if MODEL else "default",  # no machine path in docs
                        "rows": rows, "columns": cols, "cells": info,
                        "render": {"cell_px": CELL, "cycles_samples": SAMPLES, "supersample": SUPER,
                                   "strands": ROOTS}}, f,
                      indent=1)
    print("contact_sheet: wrote %s (%d x %d cells of %d px)" % (OUT, rows, cols, CELL))


main()
