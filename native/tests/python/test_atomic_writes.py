"""Every writer keeps the user's file when it cannot finish (issue 30, classes 4 and 5).

Each case runs one `perm` command whose output file already exists, under a file-size limit (RLIMIT_FSIZE)
smaller than what it writes and with SIGXFSZ ignored, as a full disk or a quota would stop it. The command must
fail (non-zero exit, the path named), the old file must be intact byte for byte, and no temporary file may be left
beside it. Then the same command without the limit must succeed and replace the file. The symlink cases plant
links at the temporary names older builds used and check that their target is never written.
"""
import json
import os
import resource
import signal
import subprocess
import sys

import pytest

import perm

PRECIOUS = b"precious: the user's own file\n"
LIMIT = 128  # bytes: every output below is larger


def _limited(limit):
    def pre():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # write() then fails with EFBIG instead of killing us
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return pre


def _run(cmd, limit=None, cwd=None):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=cwd, timeout=300,
                          preexec_fn=_limited(limit) if limit else None)


def _leftovers(folder, names):
    """Files in `folder` other than `names` (temporary files a failed write left behind)."""
    return sorted(set(os.listdir(folder)) - set(names))


@pytest.fixture(scope="module")
def inputs(tmp_path_factory, perm_cli, assets_dir):
    d = tmp_path_factory.mktemp("inputs")
    hair = d / "hair.ply"
    r = _run([perm_cli, "groom", "sample", "--seed", "3", "--out", str(hair)])
    assert r.returncode == 0, r.stderr
    cam = d / "cam.json"
    r = _run([perm_cli, "camera", "--out", str(cam)])
    assert r.returncode == 0, r.stderr
    return {"hair": str(hair), "camera": str(cam), "head": str(assets_dir / "head"),
            "model": str(assets_dir / "models" / "perm_compact.safetensors")}


# (name, the outputs the command writes, the command given the output paths). {X} are filled from `inputs`.
CASES = [
    ("groom sample --out", ["o.ply"], ["groom", "sample", "--seed", "1", "--out", "{0}"]),
    ("groom sample --params-out", ["o.json"],
     ["groom", "sample", "--seed", "1", "--out", "{dir}/hair.data", "--params-out", "{0}"]),
    ("convert to .data", ["o.data"], ["convert", "{hair}", "{0}"]),
    ("convert to .obj", ["o.obj"], ["convert", "{hair}", "{0}"]),
    ("convert to .hair", ["o.hair"], ["convert", "{hair}", "{0}"]),
    ("roots --out", ["r.txt"], ["roots", "--count", "500", "--out", "{0}"]),
    ("scalp-mask --out", ["m.png"], ["scalp-mask", "--out", "{0}"]),
    ("camera --out", ["c.json"], ["camera", "--width", "4000", "--out", "{0}"]),
    ("generate --out", ["g.data"], ["generate", "{model}", "--head", "{head}", "--roots", "300", "--out", "{0}"]),
    ("generate --params", ["p.json"],
     ["generate", "{model}", "--head", "{head}", "--roots", "300", "--out", "{dir}/g.data", "--params", "{0}"]),
    ("render-conditions PNGs", ["mask.png"],
     ["render-conditions", "{hair}", "--camera", "{camera}", "--no-head", "--out", "{dir}"]),
    ("head --out-dir", ["head.obj", "head.json"], ["head", "--out-dir", "{dir}"]),
    ("model convert", ["m.safetensors"], ["model", "convert", "{model}", "{0}", "--weights", "f16", "--force"]),
]


@pytest.mark.parametrize("name,outputs,args", CASES, ids=[c[0] for c in CASES])
def test_a_failed_write_keeps_the_old_file(tmp_path, perm_cli, inputs, name, outputs, args):
    paths = [str(tmp_path / o) for o in outputs]
    for p in paths:
        with open(p, "wb") as f:
            f.write(PRECIOUS)
    before = sorted(os.listdir(tmp_path))
    cmd = [perm_cli] + [a.format(*paths, dir=str(tmp_path), **inputs) for a in args]
    r = _run(cmd, limit=LIMIT)
    assert r.returncode != 0, "%s succeeded under a %d-byte file limit:\n%s" % (name, LIMIT, r.stdout)
    for p in paths:
        with open(p, "rb") as f:
            assert f.read() == PRECIOUS, "%s destroyed %s (stderr: %s)" % (name, p, r.stderr)
    assert str(tmp_path) in r.stderr, r.stderr  # the error names the file it could not write
    left = _leftovers(tmp_path, before)
    assert not [x for x in left if x.startswith(".")], "temporary files left: %s" % left
    if name in ("head --out-dir", "model convert"):
        return  # slow to run in full; their unlimited write is the normal path every other test takes
    r = _run(cmd)
    assert r.returncode == 0, r.stderr
    with open(paths[0], "rb") as f:
        assert f.read() != PRECIOUS  # without the limit the file is replaced


def test_python_writers_keep_the_old_file(tmp_path):
    """perm.io.write_hair, the params writer and write_file_atomic from Python, under the same limit."""
    target = tmp_path / "h.ply"
    target.write_bytes(PRECIOUS)
    code = ("import numpy as np, perm, resource, signal, sys\n"
            "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
            "resource.setrlimit(resource.RLIMIT_FSIZE, (%d, %d))\n"
            "s = perm.Strands(np.zeros((4000, 3), np.float32), np.arange(0, 4001, 40, dtype=np.int64))\n"
            "errors = 0\n"
            "for f in (lambda: perm.io.write_hair(sys.argv[1], s), lambda: perm.io.write_file_atomic(sys.argv[1], b'x' * 5000),\n"
            "          lambda: perm.io.write_text_atomic(sys.argv[1], 'y' * 5000)):\n"
            "    try:\n"
            "        f()\n"
            "    except (RuntimeError, OSError, ValueError) as e:\n"
            "        errors += 1\n"
            "        assert sys.argv[1] in str(e), e\n"
            "print(errors)\n" % (LIMIT, LIMIT))
    r = subprocess.run([sys.executable, "-c", code, str(target)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "3"
    assert target.read_bytes() == PRECIOUS
    assert os.listdir(tmp_path) == ["h.ply"]


def test_write_file_atomic_keeps_the_mode_and_replaces_a_symlink(tmp_path):
    target = tmp_path / "t.bin"
    target.write_bytes(b"old")
    os.chmod(target, 0o640)
    perm.io.write_file_atomic(str(target), b"new bytes")
    assert target.read_bytes() == b"new bytes"
    assert (os.stat(target).st_mode & 0o777) == 0o640
    victim = tmp_path / "victim"
    victim.write_bytes(PRECIOUS)
    link = tmp_path / "link.txt"
    os.symlink(victim, link)
    perm.io.write_text_atomic(str(link), "through the link?")
    assert victim.read_bytes() == PRECIOUS  # the link itself was replaced, its target never written
    assert not os.path.islink(link) and link.read_text() == "through the link?"
    with pytest.raises(RuntimeError, match="is a directory"):
        perm.io.write_file_atomic(str(tmp_path), b"x")
    with pytest.raises(RuntimeError, match="no_such_dir"):
        perm.io.write_file_atomic(str(tmp_path / "no_such_dir" / "x"), b"x")


def test_planted_temporary_names_are_never_followed(tmp_path, perm_cli, inputs):
    """Links at every temporary or probe name older builds used (OUT.tmp-perm, OUT.tmp, OUT.tmp-perm-probe,
    DIR/.perm-write-probe) pointing at a victim: the commands write their outputs and the victim is untouched."""
    victim = tmp_path / "victim"
    victim.write_bytes(PRECIOUS)
    out = tmp_path / "m.safetensors"
    cam = tmp_path / "c.json"
    for stem in (out, cam, tmp_path / "e.json"):
        for suffix in (".tmp-perm", ".tmp", ".tmp-perm-probe"):
            os.symlink(victim, str(stem) + suffix)
    os.symlink(victim, tmp_path / ".perm-write-probe")
    r = _run([perm_cli, "model", "convert", inputs["model"], str(out), "--weights", "f16", "--force"])
    assert r.returncode == 0, r.stderr
    r = _run([perm_cli, "camera", "--out", str(cam)])
    assert r.returncode == 0, r.stderr
    assert victim.read_bytes() == PRECIOUS
    assert json.loads(cam.read_text())["width"] > 0
    assert out.read_bytes()[8:9] == b"{" and out.stat().st_size > 1e6  # a safetensors file, not the victim
