"""The Python-side readers fuzzed in plain Python (issue 30): the official-checkpoint pickle reader and
converter, the official parameter .npz reader, our parameter .json reader and the groom style JSON reader.

Each test mutates valid seeds (fuzzing.py: bit flips, truncations, huge integers, deep nests, splices,
structural JSON edits) for a bounded time in a forked child limited in address space, and holds the reader
to its documented contract: it returns, or raises ValueError (its documented subclasses included) whose
message names the file. Any other exception, a case over its time limit or the child dying is a failure,
with the input saved for replay. Budget: fuzzing.budget_seconds() per reader (3 s here, 12 s when CI=true).
"""
import glob
import json
import os
import random

import numpy as np
import pytest

import perm
from perm import _pickle_reader as pr
from perm import convert as cv
from perm import groom
from perm import params as pp

import fuzzing
import perm_pickles as pk

HERE = os.path.dirname(os.path.abspath(__file__))
CORPUS = os.path.join(HERE, "..", "..", "fuzz", "corpus")


def _check(result):
    assert result["cases"] >= 200 or result["failures"], fuzzing.report(result)
    assert not result["failures"], fuzzing.report(result)


# ---- the official checkpoints: pickle reader + converter ---------------------------------------------------

FILES = ("stylegan2-raw-texture.pkl", "unet-superres.pkl", "vae-res-texture.pkl")


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    src = tmp_path_factory.mktemp("ckpt")
    pk.make_checkpoints(str(src))
    return {name: (src / name).read_bytes() for name in FILES}


def test_pickle_reader_fuzzed(checkpoints, tmp_path):
    # Seeds: the superres pickle (the smallest whole network), plus small tensor pickles in both storage
    # layouts, so that mutants reach the storage and view checks quickly.
    seeds = [checkpoints[FILES[1]],
             pk.dumps([pk.tensor(np.arange(12, dtype=np.float32).reshape(3, 4)),
                       pk.tensor(np.arange(6, dtype=np.int64), fmt="zip")]),
             pk.dumps({"G": pk.tensor(np.ones((2, 2), np.float16), param=True), "kw": pk.easydict(z_dim=512)},
                      protocol=2)]

    def target(data):
        obj = pr.load_pickle_bytes(data, "fuzz.pkl")
        if isinstance(obj, dict):
            for v in obj.values():
                if pr.module_state(v) is not None:
                    pr.state_dict(v, "fuzz.pkl")
                    pr.init_kwargs(v)

    result = fuzzing.run(target, lambda rng: fuzzing.mutate(rng, rng.choice(seeds), seeds), (ValueError,),
                         str(tmp_path), prefix="fuzz.pkl: ", seed=11)
    _check(result)


def test_converter_fuzzed_one_checkpoint_at_a_time(checkpoints, tmp_path):
    # One of the three pickles mutated, the other two intact: what perm.convert reads, end to end, with the
    # model file written to a scratch path. Errors must name the mutated file (or, for a cross-file
    # mismatch, one of the three).
    src = tmp_path / "src"
    src.mkdir()
    for name, data in checkpoints.items():
        (src / name).write_bytes(data)
    order = []

    def make(rng):
        k = rng.randrange(3)
        order.append(k)
        return bytes([k]) + fuzzing.mutate(rng, checkpoints[FILES[k]])

    def target(data):
        k, body = data[0], data[1:]
        for i, name in enumerate(FILES):
            (src / name).write_bytes(body if i == k else checkpoints[name])
        try:
            cv.convert(str(src), str(tmp_path / "out.safetensors"), force=True)
        except ValueError as e:
            if not str(e).startswith(tuple(str(src / name) for name in FILES)):
                raise AssertionError("error does not name a checkpoint: %s" % e) from None
            raise

    result = fuzzing.run(target, make, (ValueError,), str(tmp_path / "cases"), seed=12, cases_min=60,
                         case_seconds=10.0)
    _check_min(result, 60)


def _check_min(result, n):
    assert result["cases"] >= n or result["failures"], fuzzing.report(result)
    assert not result["failures"], fuzzing.report(result)


# ---- parameter files: the official .npz and our .json ------------------------------------------------------

@pytest.fixture(scope="module")
def param_seeds(tmp_path_factory):
    d = tmp_path_factory.mktemp("params")
    rng = np.random.default_rng(3)
    wplus = pp.Params(theta=rng.standard_normal((8, 16)).astype(np.float32),
                      beta=rng.standard_normal((14, 16)).astype(np.float32),
                      roots=(rng.standard_normal((5, 3)) * 0.05).astype(np.float32), theta_seed=4, truncation=0.7)
    sample = pp.Params(theta=rng.standard_normal(16).astype(np.float32), beta=rng.standard_normal(16).astype(np.float32),
                       theta_space="z", beta_space="w")
    out = {"npz": [], "json": []}
    for i, p in enumerate((wplus, sample)):
        pp.export_official(str(d / ("%d.npz" % i)), p)
        out["npz"].append((d / ("%d.npz" % i)).read_bytes())
        pp.save_json(str(d / ("%d.json" % i)), p)
        out["json"].append((d / ("%d.json" % i)).read_bytes())
    # np.savez_compressed too: the reader streams deflated members
    import io
    b = io.BytesIO()
    np.savez_compressed(b, theta=wplus.theta, beta=wplus.beta, roots=pp.official_from_ours(wplus.roots))
    out["npz"].append(b.getvalue())
    return out


def test_official_npz_reader_fuzzed(param_seeds, tmp_path):
    path = str(tmp_path / "fuzz.npz")
    seeds = param_seeds["npz"]

    def target(data):
        with open(path, "wb") as f:
            f.write(data)
        pp.load(path)

    result = fuzzing.run(target, lambda rng: fuzzing.mutate(rng, rng.choice(seeds), seeds), (ValueError,),
                         str(tmp_path / "cases"), prefix=path, seed=13)
    _check(result)


def test_parameter_json_reader_fuzzed(param_seeds, tmp_path):
    path = str(tmp_path / "fuzz.json")
    seeds = param_seeds["json"]

    def target(data):
        with open(path, "wb") as f:
            f.write(data)
        pp.load_json(path)

    result = fuzzing.run(target, lambda rng: fuzzing.json_mutant(rng, seeds), (ValueError,),
                         str(tmp_path / "cases"), prefix=path, seed=14)
    _check(result)


# ---- groom styles ------------------------------------------------------------------------------------------

def test_style_json_reader_fuzzed(tmp_path):
    seeds = [open(p, "rb").read() for p in sorted(glob.glob(os.path.join(CORPUS, "style", "*.json")))]
    seeds.append(groom.validate_style(seeds[-1].decode()).encode())
    assert len(seeds) >= 3

    def target(data):
        groom.validate_style(data.decode("utf-8", "replace"))

    result = fuzzing.run(target, lambda rng: fuzzing.json_mutant(rng, seeds), (ValueError,),
                         str(tmp_path / "cases"), seed=15)
    _check(result)


# ---- batch: the spec file and the manifest a resumed run reads ----------------------------------------------

BATCH_SPECS = (
    {"out": "run1", "seeds": "0-2,7", "grid": {"truncation": [0.5, 1.0]}},
    {"out": "o", "seeds": [5], "roots": 200, "points": 16, "kernels": "x86-64-v2", "format": "data",
     "outputs": "hair,params", "render": {"samples": 16, "size": 256}, "blender": {"timeout_s": 60, "threads": 2}},
)


def test_batch_spec_reader_fuzzed(tmp_path):
    from perm import batch
    path = str(tmp_path / "fuzz_spec.json")
    seeds = [json.dumps(d).encode() for d in BATCH_SPECS]

    def target(data):
        with open(path, "wb") as f:
            f.write(data)
        batch.load_spec(path)

    # Every refusal is a SpecError whose message starts "spec:" (the batch CLI prints it as it is).
    result = fuzzing.run(target, lambda rng: fuzzing.json_mutant(rng, seeds), (batch.SpecError,),
                         str(tmp_path / "cases"), prefix="spec:", seed=16)
    _check(result)


def test_batch_spec_that_is_not_utf8_or_nested_too_deeply_is_a_spec_error(tmp_path):
    from perm import batch
    path = tmp_path / "s.json"
    for body, msg in ((b'{"out": "\xff", "seeds": [1]}', "not UTF-8 text"), (b"[" * 100000, "nested too deeply")):
        path.write_bytes(body)
        with pytest.raises(batch.SpecError, match="^spec: %s: %s" % (path, msg)):
            batch.load_spec(str(path))
    with pytest.raises(batch.SpecError, match="^spec: %s: cannot be read" % tmp_path):
        batch.load_spec(str(tmp_path))  # a directory
    # Found by the fuzzing: a huge range was expanded before its bounds were checked (MemoryError, OverflowError).
    for seeds, msg in (("0-99999999999", "expected integers in 0..2147483647"),
                       ("0-" + "9" * 30, "expected integers in 0..2147483647"),
                       ("0-2000000", "more than 1000000 styles")):
        path.write_text(json.dumps({"out": "o", "seeds": seeds}))
        with pytest.raises(batch.SpecError, match="^spec: seeds: %s" % msg):
            batch.load_spec(str(path))


def test_batch_manifest_reader_fuzzed(tmp_path):
    # A resumed run reads what a killed or foreign writer left: any line that is not a record is skipped,
    # nothing raises.
    from perm import batch
    out = tmp_path / "run"
    out.mkdir()
    good = [json.dumps({"name": "style_%04d" % i, "seed": i, "files": {"hair": "style_%04d.data" % i}})
            for i in range(3)]
    seeds = ["\n".join(good).encode() + b"\n", (good[0] + "\n" + good[1][:17]).encode()]

    def target(data):
        (out / "manifest.jsonl").write_bytes(data)
        records = batch.read_manifest(str(out))
        assert isinstance(records, dict) and all(isinstance(k, str) for k in records)

    result = fuzzing.run(target, lambda rng: fuzzing.mutate(rng, fuzzing.json_mutant(rng, seeds), seeds), (),
                         str(tmp_path / "cases"), seed=17)
    _check(result)


# ---- the harness itself ------------------------------------------------------------------------------------

def test_the_harness_reports_wrong_exceptions_hangs_and_memory_blowups(tmp_path):
    # A fuzz test must be able to fail: a reader that raises TypeError, one that loops, and one that allocates
    # what a header declares are each caught, with the input saved.
    def wrong_type(data):
        if len(data) % 2:
            raise TypeError("odd")

    def hangs(data):
        while True:
            pass

    def allocates(data):
        bytearray(4 << 30)  # what a declared size of 4 GiB would do

    for target, why in ((wrong_type, "raised TypeError"), (hangs, "ran past"), (allocates, "raised MemoryError")):
        r = fuzzing.run(target, lambda rng: bytes(rng.randrange(256) for _ in range(rng.randint(1, 9))),
                        (ValueError,), str(tmp_path), seed=1, cases_min=5, seconds=0.5, case_seconds=0.5)
        assert r["failures"] and r["failures"][0]["why"].startswith(why), fuzzing.report(r)
        assert os.path.isfile(r["failures"][0]["input"])
    # A ValueError without the input's name breaks the contract when a prefix is asked for.
    def anonymous(data):
        raise ValueError("bad")
    r = fuzzing.run(anonymous, lambda rng: b"x", (ValueError,), str(tmp_path), prefix="f.npz", seed=2, cases_min=3,
                    seconds=0.1)
    assert r["failures"] and "without naming the input" in r["failures"][0]["why"]
    # The mutants depend only on the seed.
    a, b = random.Random(5), random.Random(5)
    assert [fuzzing.mutate(a, b"abc123") for _ in range(50)] == [fuzzing.mutate(b, b"abc123") for _ in range(50)]


# ---- what the fuzzing found, kept as plain regression tests ------------------------------------------------

def test_pickle_stand_in_errors_name_the_file():
    # _codecs.encode with a foreign encoding is refused by a module-level stand-in that does not know the file
    data = pk.dumps(pk.Reduced(pk.GlobalRef("_codecs", "encode"), ("abc", "rot13")), protocol=2)
    with pytest.raises(pr.PickleFormatError, match=r"^x\.pkl: _codecs\.encode with str/'rot13' is not allowed"):
        pr.load_pickle_bytes(data, "x.pkl")


def _zip(members, method=None):
    import io
    import zipfile
    b = io.BytesIO()
    with zipfile.ZipFile(b, "w", method or zipfile.ZIP_STORED) as z:
        for name, body in members:
            z.writestr(name, body)
    return b.getvalue()


def _stored_zip_with_an_empty_name(body):
    """One stored member named "" (zipfile refuses to write that name, but reads it)."""
    import struct
    import zlib
    crc, n = zlib.crc32(body), len(body)
    local = struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 0, 0, 0, crc, n, n, 0, 0) + body
    central = struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 0, 0, 0, crc, n, n, 0, 0, 0, 0, 0, 0, 0)
    return local + central + struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, 1, 1, len(central), len(local), 0)


def test_npz_with_an_empty_member_name_or_corrupt_deflate_data_is_a_value_error(tmp_path):
    import io
    import zipfile
    b = io.BytesIO()
    np.save(b, np.zeros((8, 512), np.float32))
    good = b.getvalue()
    path = tmp_path / "p.npz"
    path.write_bytes(_stored_zip_with_an_empty_name(good))
    with pytest.raises(ValueError, match="^%s: " % path):
        pp.load(str(path))
    raw = bytearray(_zip([("theta.npy", good), ("beta.npy", good)], zipfile.ZIP_DEFLATED))
    at = raw.find(b"theta.npy") + len("theta.npy") + 4  # inside the first member's deflate stream
    raw[at:at + 8] = b"\xff" * 8
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="^%s: " % path):
        pp.load(str(path))


def test_parameter_json_with_huge_or_deeply_nested_values_is_a_value_error(tmp_path):
    path = tmp_path / "p.json"
    base = '{"frame": "blender", "theta": [%s, 0], "theta_shape": [1, 2], "beta": [0, 0], "beta_shape": [1, 2]%s}'
    for theta, extra, msg in (("1" + "0" * 400, "", "theta: expected a list of numbers"),
                              ("0", ', "truncation": 1' + "0" * 400, "truncation: expected psi in 0..2"),
                              ("0", ', "note": ' + "[" * 100000, "not a JSON parameter file")):
        path.write_text(base % (theta, extra))
        with pytest.raises(ValueError, match="^%s: %s" % (path, msg)):
            pp.load_json(str(path))


def test_native_errors_quoting_bytes_that_are_not_utf8_keep_their_message(tmp_path):
    # pybind11 used to raise a bare ValueError() / RuntimeError() when what() was not valid UTF-8: the JSON
    # parser quotes a partial UTF-8 sequence, the hair readers a token of the file.
    with pytest.raises(ValueError, match=r"groom style JSON: .*parse error") as err:
        groom.validate_style('{"a":\u00e9}')
    assert str(err.value)
    bad = tmp_path / "bad.obj"
    bad.write_bytes(b"v 0 0 \xff\xfe\nl 1 1\n")
    with pytest.raises(RuntimeError, match=r"bad\.obj.*\\xff\\xfe"):
        perm.io.read_hair(str(bad))
