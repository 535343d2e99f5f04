"""Package the add-on: a legacy add-on zip (3.4-4.1) and a 4.2+ extension zip with a wheel of perm.

    /usr/bin/python3 addon/tools/package.py --native build/python --out dist/

The only supported way to install the add-on: the zips carry the native module, our head and the model, which a
zip of the bare addon/perm_hair folder does not. --native is required, and each module must come from a portable
build (the default; a -DPERM_NATIVE_ARCH=ON module runs only on the CPU that built it and is refused). What the
module needs from the user's system (glibc, libstdc++, libgomp, libpng: read from its ELF symbol versions and
NEEDED entries) is written to README.txt in both zips and as a comment in blender_manifest.toml.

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
import subprocess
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
        semantic = os.path.join(REPO, "assets", "models", "perm_compact.semantic.json")
        if os.path.isfile(semantic):  # its semantic sliders, measured (addon/tools/measure_semantic.py)
            yield semantic, "perm_hair/models/perm_compact.semantic.json"
    presets = os.path.join(REPO, "assets", "presets")  # the preset library (addon/tools/make_presets.py)
    if os.path.isdir(presets):
        for f in sorted(os.listdir(presets)):
            if f.endswith(".json"):
                yield os.path.join(presets, f), "perm_hair/presets/" + f


def native_module(native_dir):
    """The one perm/_perm.cpython-*.so in native_dir (SystemExit otherwise)."""
    sos = glob.glob(os.path.join(native_dir, "perm", "_perm.cpython-*.so"))
    if len(sos) != 1:
        raise SystemExit("package: expected one perm/_perm.cpython-*.so in %s, found %d (build it with "
                         "bash native/scripts/build.sh --lean)" % (native_dir, len(sos)))
    return sos[0]


def build_arch(so_path):
    """'portable' or 'native', from the marker the library compiles in (native/src/cpu/dispatch.cpp)."""
    data = open(so_path, "rb").read()
    m = re.search(rb"PERM_BUILD_ARCH=([a-z]+);", data)
    if not m:
        raise SystemExit("package: %s has no build marker (built before the portable kernels?): rebuild it" % so_path)
    return m.group(1).decode()


def _version_key(v):
    return tuple(int(x) for x in re.findall(r"\d+", v))


def requirements(so_path):
    """What the module needs from the system, from `objdump -p` (binutils): {'needed': [sonames],
    'versions': {'GLIBC': '2.32', 'GLIBCXX': '3.4.30', ...}} (the newest version of each symbol set)."""
    try:
        text = subprocess.run(["objdump", "-p", so_path], check=True, capture_output=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        raise SystemExit("package: objdump -p %s failed (%s): install binutils" % (so_path, e))
    needed = re.findall(r"^\s*NEEDED\s+(\S+)", text, re.M)
    versions = {}
    for name, ver in re.findall(r"\b(GLIBC|GLIBCXX|CXXABI|GCC|GOMP|OMP)_([0-9][0-9.]*)\b", text):
        if name not in versions or _version_key(ver) > _version_key(versions[name]):
            versions[name] = ver
    return {"needed": needed, "versions": versions}


def requirements_text(mods):
    """README.txt of the packages: per module, the CPU, the glibc and the libraries it needs."""
    lines = ["Perm Hair %s: what the native module needs on the user's machine" % VERSION, ""]
    for so, req in mods:
        v = req["versions"]
        lines += ["%s" % os.path.basename(so),
                  "  CPU: any x86-64 with SSE4.2 (x86-64-v2, 2009 on); AVX2+FMA and AVX-512 are used when present",
                  "  glibc >= %s (Linux)" % v.get("GLIBC", "?"),
                  "  libstdc++ with GLIBCXX_%s (GCC %s or newer's runtime)" % (v.get("GLIBCXX", "?"),
                                                                              _gcc_of(v.get("GLIBCXX", ""))),
                  "  shared libraries: %s" % ", ".join(req["needed"]), ""]
    lines += ["On Debian/Ubuntu the libraries come with: libc6, libstdc++6, libgomp1, libpng16-16.",
              "Check from a terminal: ldd perm/_perm*.so (every line must resolve).", ""]
    return "\n".join(lines)


def _gcc_of(glibcxx):
    # libstdc++ symbol version -> the GCC release that introduced it (the ones a modern toolchain emits).
    table = {"3.4.28": "9.3", "3.4.29": "11", "3.4.30": "12", "3.4.31": "13", "3.4.32": "14", "3.4.33": "15"}
    return table.get(glibcxx, "?")


def check_portable(so_path):
    arch = build_arch(so_path)
    if arch != "portable":
        raise SystemExit("package: %s is a %s-arch build (-DPERM_NATIVE_ARCH=ON): it runs only on CPUs like the one "
                         "that built it. Package a portable build (bash native/scripts/build.sh --lean)." % (so_path, arch))


def build_wheel(native_dir, out_dir):
    so = native_module(native_dir)
    m = re.search(r"cpython-(\d)(\d+)", os.path.basename(so))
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
    ap.add_argument("--native", action="append", default=[], required=True,
                    help="folder holding a built perm package (build/python); once per CPython targeted")
    ap.add_argument("--out", default="dist")
    a = ap.parse_args()
    mods = []
    for d in a.native:
        so = native_module(d)
        check_portable(so)
        mods.append((so, requirements(so)))
    readme = requirements_text(mods)
    glibc = max((r["versions"].get("GLIBC", "0") for _, r in mods), key=_version_key)
    os.makedirs(a.out, exist_ok=True)
    wheels = [build_wheel(d, a.out) for d in a.native]
    legacy = os.path.join(a.out, "perm_hair-%s-legacy.zip" % VERSION)
    with zipfile.ZipFile(legacy, "w", zipfile.ZIP_DEFLATED) as z:
        for full, arc in list(_addon_files()) + list(_asset_files()):
            z.write(full, arc)
        z.writestr("perm_hair/README.txt", readme)
        for f in glob.glob(os.path.join(a.native[0], "perm", "*")):
            if os.path.isfile(f) and not f.endswith(".pyc"):
                z.write(f, "perm_hair/native/perm/" + os.path.basename(f))
    ext = os.path.join(a.out, "perm_hair-%s-extension.zip" % VERSION)
    with zipfile.ZipFile(ext, "w", zipfile.ZIP_DEFLATED) as z:
        for full, arc in list(_addon_files()) + list(_asset_files()):
            arc = arc[len("perm_hair/"):]
            if arc == "blender_manifest.toml":
                text = open(full).read()
                # top-level keys: before the first [table]
                line = ("# The native module needs glibc >= %s, libstdc++, libgomp and libpng (README.txt).\n"
                        "wheels = [%s]\n" % (glibc, ", ".join('"./wheels/%s"' % n for _, n in wheels)))
                cut = text.find("\n[")
                text = text + line if cut < 0 else text[:cut + 1] + line + text[cut + 1:]
                z.writestr(arc, text)
            else:
                z.write(full, arc)
        z.writestr("README.txt", readme)
        for path, name in wheels:
            z.write(path, "wheels/" + name)
    print("package: %s, %s%s" % (legacy, ext, "".join(", " + p for p, _ in wheels)))
    print("package: the native module needs glibc >= %s (README.txt in the zips)" % glibc)


if __name__ == "__main__":
    main()
