"""Measure a model's semantic sliders and write them beside it (MODEL.semantic.json), so the add-on has them
without measuring (for the shipped model: assets/models/perm_compact.semantic.json, packaged with it).

    PYTHONPATH=build/python:addon /usr/bin/python3 addon/tools/measure_semantic.py assets/models/perm_compact.safetensors
        [--samples 96] [--leak-samples 24] [--out FILE]

Prints each slider's measured change per step and its leakage into the other descriptors (in units of their
spread over the samples). The same code (perm_hair.core.semantic) runs in Blender for any other model file.
"""
import argparse
import os
import sys
import time

here = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(here))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("model")
    ap.add_argument("--samples", type=int, default=96)
    ap.add_argument("--leak-samples", type=int, default=24)
    ap.add_argument("--out", default="")
    a = ap.parse_args()
    from perm_hair.core import model, semantic
    if not os.path.isfile(a.model):
        raise SystemExit("%s: model file not found" % a.model)
    entry = model.get_model(os.path.abspath(a.model))
    t0 = time.time()
    sliders = semantic.measure(entry, samples=a.samples, leak_samples=a.leak_samples)
    out = a.out or os.path.splitext(a.model)[0] + ".semantic.json"
    semantic.store(entry, sliders, path=out, samples=a.samples, leak_samples=a.leak_samples)
    print("%s: semantic sliders of %s (%d samples, %.0f s)" % (out, os.path.basename(a.model), a.samples,
                                                              time.time() - t0))
    for s in sliders:
        print("  %-34s leakage: %s" % (s.label(), ", ".join("%s %+.2f" % kv for kv in s.leakage.items())))


if __name__ == "__main__":
    main()
