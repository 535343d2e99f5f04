"""Batch hairstyles in headless Blender: per seed a .blend, a hair file, the parameters (JSON) and optionally
a Cycles PNG, with one progress line per style and a summary.

    blender -b -P addon/perm_hair/batch.py -- --seeds 0-99 --out DIR [--render] [--roots N]
        [--points P] [--format ply|data|hair] [--model FILE] [--samples S] [--size PX] [--truncation PSI]
        [--no-beta-rule]

Seeds: 'A-B' (inclusive) or a comma list ('1,5,9'); seed s gives θ seed s and β seed s, β drawn for θ seed s's
haircut under the model's β rejection rule (as the add-on does; --no-beta-rule: β seed s alone). Exit status 0 when
every style was written, 1 when some failed (each failure is named), 2 for bad arguments.
"""
import argparse
import json
import os
import sys
import time


def parse_seeds(text):
    seeds = []
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part[1:]:
            a, b = part.split("-", 1)
            a, b = int(a), int(b)
            if b < a:
                raise ValueError("--seeds: range %s runs backwards" % part)
            seeds.extend(range(a, b + 1))
        else:
            seeds.append(int(part))
    if not seeds or min(seeds) < 0:
        raise ValueError("--seeds: expected A-B or a comma list of non-negative integers, got %r" % text)
    return seeds


def parse_args(argv):
    ap = argparse.ArgumentParser(prog="batch.py", description="Perm hairstyles in headless Blender")
    ap.add_argument("--seeds", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--render", action="store_true")
    ap.add_argument("--roots", type=int, default=10000)
    ap.add_argument("--points", type=int, default=32)
    ap.add_argument("--format", choices=("ply", "data", "hair"), default="ply")
    ap.add_argument("--model", default="")
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--truncation", type=float, default=0.7)
    ap.add_argument("--no-beta-rule", dest="beta_rule", action="store_false",
                    help="draw β from its seed alone, without the model's β rejection rule")
    a = ap.parse_args(argv)
    a.seed_list = parse_seeds(a.seeds)
    return a


def main(argv):
    import bpy
    from perm_hair import api, hair
    from perm_hair.core import native

    try:
        args = parse_args(argv)
    except (ValueError, SystemExit) as err:
        print("batch: %s" % err, file=sys.stderr)
        return 2
    if native.load() is None:
        print("batch: %s" % native.status(), file=sys.stderr)
        return 1
    os.makedirs(args.out, exist_ok=True)
    t_all = time.perf_counter()
    failures, done = [], 0
    for i, seed in enumerate(args.seed_list):
        t0 = time.perf_counter()
        stem = os.path.join(args.out, "style_%05d" % seed)
        try:
            bpy.ops.wm.read_factory_settings(use_empty=True)
            obj = api.generate(seed_theta=seed, seed_beta=seed, roots=args.roots, points=args.points,
                               model_path=args.model, truncation=args.truncation, beta_rule=args.beta_rule)
            api.export(obj, stem + "." + args.format)
            info = {"seed": seed, "params": hair.get_params(obj).to_dict(),
                    "report": json.loads(obj["perm_report"]), "hair_file": os.path.basename(stem + "." + args.format),
                    "blend": os.path.basename(stem + ".blend")}
            if args.render:
                api.render(stem + ".png", samples=args.samples, size=args.size)
                info["render"] = os.path.basename(stem + ".png")
            api.save_blend(stem + ".blend")
            native.load().io.write_text_atomic(stem + ".json", json.dumps(info, indent=1, sort_keys=True))
            done += 1
            print("batch: [%d/%d] seed %d: %d strands, %.1f s -> %s.*" % (
                i + 1, len(args.seed_list), seed, info["report"].get("kept", 0), time.perf_counter() - t0, stem),
                flush=True)
        except (ValueError, RuntimeError, OSError) as err:
            failures.append((seed, str(err)))
            print("batch: [%d/%d] seed %d FAILED: %s" % (i + 1, len(args.seed_list), seed, err), flush=True)
    print("batch: summary: %d of %d styles written to %s in %.1f s%s" % (
        done, len(args.seed_list), os.path.abspath(args.out), time.perf_counter() - t_all,
        "" if not failures else "; failed seeds: " + ", ".join(str(s) for s, _ in failures)), flush=True)
    return 0 if not failures else 1


if __name__ == "__main__":
    here = os.path.dirname(os.path.abspath(__file__))
    sys.path.insert(0, os.path.dirname(here))  # addon/ on sys.path: import perm_hair
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    code = main(argv)
    sys.exit(code)
