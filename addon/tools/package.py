"""Package the add-on: a legacy add-on zip (3.4-4.1) and a 4.2+ extension zip with a wheel of perm.

    /usr/bin/python3 addon/tools/package.py --native build/python --out dist/

Writes dist/perm_hair-<version>-legacy.zip (perm_hair/ with the native module copied to perm_hair/native/)
and dist/perm_hair-<version>-extension.zip (manifest listing wheels/perm-<v>-<tag>-<tag>-linux_x86_64.whl).
Both carry our head (assets/head -> perm_hair/assets/head) and the shipped default model
(assets/models/perm_compact.safetensors -> perm_hair/models/), so an installed add-on needs no checkout.
The wheel's tag comes from the compiled module's name (cpython-311 -> cp311): build the module once per
Python you target and pass each folder with --native.
"""
import argparse
import base64
import glob
import hashlib
import os
import re
import zipfile

HERE = os.path.dirname(os.path.abspath(__file__))
ADDON = os.path.join(os.path.dirname(HERE), "perm_hair")
REPO = os.path.dirname(os.path.dirname(HERE))
VERSION = "0.1.0"


def _addon_files():
    for root, dirs, files in os.walk(ADDON):
        dirs[:] = [d for d in dirs if d not in ("__pycache__", "native", "wheels")]
        for f in files:
            if not f.endswith(".pyc"):
                full = os.path.join(root, f)
                yield full, os.path.relpath(full, os.path.dirname(ADDON))


def _asset_files():
    """(path, arc under perm_hair/) of the head and the shipped model: where core/model.py looks first."""
    head = os.path.join(REPO, "assets", "head")
    if not os.path.isfile(os.path.join(head, "head.obj")):
        raise SystemExit("package: %s/head.obj not found (the add-on needs our head)" % head)
    for f in sorted(os.listdir(head)):
        if os.path.isfile(os.path.join(head, f)):
            yield os.path.join(head, f), "perm_hair/assets/head/" + f
    model = os.path.join(REPO, "assets", "models", "perm_compact.safetensors")
    if os.path.isfile(model):
        yield model, "perm_hair/models/perm_compact.safetensors"


def build_wheel(native_dir, out_dir):
    sos = glob.glob(os.path.join(native_dir, "perm", "_perm.cpython-*.so"))
    if len(sos) != 1:
        raise SystemExit("package: expected one perm/_perm.cpython-*.so in %s, found %d" % (native_dir, len(sos)))
    m = re.search(r"cpython-(\d)(\d+)", os.path.basename(sos[0]))
    tag = "cp%s%s" % m.groups()
    name = "perm-%s-%s-%s-linux_x86_64.whl" % (VERSION, tag, tag)
    path = os.path.join(out_dir, name)
    record = []
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        def add(arc, data):
            z.writestr(arc, data)
            digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
            record.append("%s,sha256=%s,%d" % (arc, digest, len(data)))
        for f in sorted(glob.glob(os.path.join(native_dir, "perm", "*"))):
            if os.path.isfile(f) and not f.endswith(".pyc"):
                add("perm/" + os.path.basename(f), open(f, "rb").read())
        di = "perm-%s.dist-info" % VERSION
        add(di + "/METADATA", ("Metadata-Version: 2.1\nName: perm\nVersion: %s\nSummary: Perm hair model (native)\n"
                               % VERSION).encode())
        add(di + "/WHEEL", ("Wheel-Version: 1.0\nGenerator: perm_hair package.py\nRoot-Is-Purelib: false\n"
                            "Tag: %s-%s-linux_x86_64\n" % (tag, tag)).encode())
        record.append(di + "/RECORD,,")
        z.writestr(di + "/RECORD", "\n".join(record) + "\n")
    return path, name


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--native", action="append", default=[], help="folder holding the built perm package")
    ap.add_argument("--out", default="dist")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    wheels = [build_wheel(d, a.out) for d in a.native]
    legacy = os.path.join(a.out, "perm_hair-%s-legacy.zip" % VERSION)
    with zipfile.ZipFile(legacy, "w", zipfile.ZIP_DEFLATED) as z:
        for full, arc in list(_addon_files()) + list(_asset_files()):
            z.write(full, arc)
        if a.native:
            for f in glob.glob(os.path.join(a.native[0], "perm", "*")):
                if os.path.isfile(f):
                    z.write(f, "perm_hair/native/perm/" + os.path.basename(f))
    ext = os.path.join(a.out, "perm_hair-%s-extension.zip" % VERSION)
    with zipfile.ZipFile(ext, "w", zipfile.ZIP_DEFLATED) as z:
        for full, arc in list(_addon_files()) + list(_asset_files()):
            arc = arc[len("perm_hair/"):]
            if arc == "blender_manifest.toml":
                text = open(full).read()
                if wheels:  # a top-level key: before the first [table]
                    line = "wheels = [%s]\n" % ", ".join('"./wheels/%s"' % n for _, n in wheels)
                    cut = text.find("\n[")
                    text = text + line if cut < 0 else text[:cut + 1] + line + text[cut + 1:]
                z.writestr(arc, text)
            else:
                z.write(full, arc)
        for path, name in wheels:
            z.write(path, "wheels/" + name)
    print("package: %s, %s%s" % (legacy, ext, "".join(", " + p for p, _ in wheels)))


if __name__ == "__main__":
    main()
