"""Inputs that are not files, never end or claim huge sizes are refused up front (issue 30, classes 2 and 3):
a clear error naming the file and what was wrong, quickly, without allocating what the input claims."""
import os
import struct
import subprocess
import threading
import zlib

import pytest

import perm


def _run(cmd, timeout=60):
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                          env=dict(os.environ, OMP_NUM_THREADS="1"))


def _png_header_only(path, w, h):
    """A PNG whose header says w x h, with one tiny IDAT: the size check comes before any pixel is decoded."""
    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xffffffff)
    data = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)) +
            chunk(b"IDAT", zlib.compress(b"\x00" * 16)) + chunk(b"IEND", b""))
    with open(path, "wb") as f:
        f.write(data)


def test_a_directory_named_like_a_model_is_refused(tmp_path):
    d = tmp_path / "x.safetensors"
    d.mkdir()
    with pytest.raises(RuntimeError, match="is a directory"):
        perm.io.read_safetensors(str(d))


def test_a_fifo_or_dev_zero_as_camera_or_style_fails_at_once(tmp_path, perm_cli, assets_dir):
    fifo = tmp_path / "cam.json"
    os.mkfifo(fifo)
    hair = tmp_path / "h.ply"
    r = _run([perm_cli, "groom", "sample", "--seed", "1", "--out", str(hair)])
    assert r.returncode == 0, r.stderr
    # nobody ever writes to the FIFO: a blocking open would hang here until the timeout
    r = _run([perm_cli, "render-conditions", str(hair), "--camera", str(fifo), "--no-head", "--out",
              str(tmp_path / "out")], timeout=30)
    assert r.returncode != 0 and "not a regular file" in r.stderr, r.stderr
    r = _run([perm_cli, "render-conditions", str(hair), "--camera", "/dev/zero", "--no-head", "--out",
              str(tmp_path / "out")], timeout=30)
    assert r.returncode != 0 and "/dev/zero" in r.stderr and "not a regular file" in r.stderr, r.stderr
    r = _run([perm_cli, "groom", "sample", "--style", "/dev/zero", "--out", str(tmp_path / "g.ply")], timeout=30)
    assert r.returncode != 0 and "not a regular file" in r.stderr, r.stderr


def test_a_big_json_is_refused_by_its_size(tmp_path, perm_cli):
    big = tmp_path / "style.json"
    with open(big, "wb") as f:
        f.truncate(8 << 20)  # a sparse 8 MiB file: no style is that big
    r = _run([perm_cli, "groom", "sample", "--style", str(big), "--out", str(tmp_path / "g.ply")])
    assert r.returncode != 0 and "8388608 bytes" in r.stderr, r.stderr


def test_a_png_that_claims_64_megapixels_is_refused_before_decoding(tmp_path, perm_cli):
    png = tmp_path / "huge.png"
    _png_header_only(str(png), 8000, 8000)
    assert png.stat().st_size < 200
    r = _run([perm_cli, "orientation-map", str(png), "--out", str(tmp_path / "o.png")], timeout=30)
    assert r.returncode != 0 and "8000x8000" in r.stderr and "40 Mpx" in r.stderr, r.stderr


def test_reading_a_fifo_from_python_does_not_block(tmp_path):
    fifo = tmp_path / "hair.safetensors"
    os.mkfifo(fifo)
    result = {}

    def read():
        try:
            perm.io.read_safetensors(str(fifo))
        except RuntimeError as e:
            result["error"] = str(e)
    t = threading.Thread(target=read, daemon=True)
    t.start()
    t.join(20)
    assert not t.is_alive(), "read_safetensors blocked on a FIFO"
    assert "not a regular file" in result.get("error", ""), result


def test_info_on_nan_points_names_them_and_measures_the_rest(tmp_path, perm_cli):
    import numpy as np
    a = np.zeros((10, 5, 3), np.float32)
    a[:, :, 2] = np.linspace(0, 0.2, 5)  # 20 cm straight strands
    a[3, 2, 0] = np.nan
    a[7, 4, 1] = np.inf
    p = tmp_path / "nan.npy"
    np.save(p, a)
    r = _run([perm_cli, "info", str(p)])
    assert r.returncode == 0, r.stderr
    assert "2 strands have NaN or infinite points (the first: strand 3)" in r.stdout, r.stdout
    assert "nan" not in r.stdout.split("warning")[-1].split("\n", 1)[1].lower(), r.stdout


def test_aliased_safetensors_entries_are_refused_before_their_bytes_are_copied(tmp_path, perm_cli):
    # 2 000 entries over one 1 MiB range: the overlap is found from the header alone. Under a 1 GiB address
    # space limit the reader must fail with the overlap (copying first needed 2 GB and ended in bad_alloc).
    import json
    import resource
    n = 1 << 20
    hdr = json.dumps({"t%04d" % i: {"dtype": "U8", "shape": [n], "data_offsets": [0, n]} for i in range(2000)}).encode()
    path = tmp_path / "alias.safetensors"
    path.write_bytes(struct.pack("<Q", len(hdr)) + hdr + b"\0" * n)

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (1 << 30, 1 << 30))
    r = subprocess.run([perm_cli, "info", str(path)], capture_output=True, text=True, timeout=60, preexec_fn=limit,
                       env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode != 0 and "overlaps tensor" in r.stderr and "alias.safetensors" in r.stderr, r.stderr


def test_a_config_asking_for_gigabytes_is_refused_before_building(tmp_path, perm_cli, assets_dir):
    # the shipped weights with a config whose mapping network would be 65 536 x 65 536 (17 GB per layer):
    # refused from the sizes alone, well inside a 2 GiB address space (it used to be killed for memory)
    import json
    import resource
    tensors, meta = perm.io.read_safetensors(os.path.join(assets_dir, "models", "perm_compact.safetensors"))
    cfg = json.loads(meta["config"])
    cfg["guide"]["z_dim"] = cfg["guide"]["w_dim"] = 65536
    meta["config"] = json.dumps(cfg)
    path = tmp_path / "huge.safetensors"
    perm.io.write_safetensors(str(path), tensors, meta)

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (2 << 30, 2 << 30))
    r = subprocess.run([perm_cli, "generate", str(path), "--head", os.path.join(assets_dir, "head"), "--roots", "10",
                        "--out", str(tmp_path / "g.data")], capture_output=True, text=True, timeout=120,
                       preexec_fn=limit, env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert r.returncode != 0 and "needs at least" in r.stderr and "huge.safetensors" in r.stderr, r.stderr
    assert not (tmp_path / "g.data").exists()


def test_a_bad_output_path_fails_before_the_work(tmp_path, perm_cli, assets_dir):
    """An unknown extension or a missing folder is reported, naming the option, before any fitting or sampling
    (it used to surface after a minute of fit-image, and the fit was lost)."""
    model = os.path.join(assets_dir, "models", "perm_compact.safetensors")
    head = os.path.join(assets_dir, "head")
    img = os.path.join(assets_dir, "test_images")
    missing = str(tmp_path / "no_such_folder")
    cases = [
        (["fit-image", os.path.join(img, "astronaut.png"), "--mask", os.path.join(img, "astronaut_hair_mask.png"),
          "--camera", os.path.join(img, "astronaut_camera.json"), "--model", model, "--out", str(tmp_path / "f.perm")],
         "--out: ", "unknown hair file extension 'perm'"),
        (["fit-image", os.path.join(img, "astronaut.png"), "--mask", os.path.join(img, "astronaut_hair_mask.png"),
          "--camera", os.path.join(img, "astronaut_camera.json"), "--model", model, "--out", str(tmp_path / "f.ply"),
          "--overlay", missing + "/o.png"], "--overlay: ", "does not exist"),
        (["generate", model, "--head", head, "--out", str(tmp_path / "g.data"), "--guides", str(tmp_path / "g.txt")],
         "--guides: ", "unknown hair file extension 'txt'"),
        (["generate", model, "--head", head, "--out", str(tmp_path / "g.data"), "--params", missing + "/p.json"],
         "--params: ", "does not exist"),
        (["groom", "sample", "--out", str(tmp_path / "s.ply"), "--params-out", missing + "/s.json"],
         "--params-out: ", "does not exist"),
        (["model", "fit-theta-prior", model, missing + "/m.safetensors", "--remove"], "OUT: ", "does not exist"),
    ]
    for args, option, why in cases:
        r = _run([perm_cli, *args])
        assert r.returncode != 0, args
        assert option in r.stderr and why in r.stderr, (args, r.stderr)
        assert "step" not in r.stdout and "strands" not in r.stdout, (args, r.stdout)  # no work was done
    assert sorted(os.listdir(tmp_path)) == [], os.listdir(tmp_path)  # nothing written
