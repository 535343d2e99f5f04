"""Negative, NaN, infinite and huge numbers for the CLI's numeric options (issue 30, class 6): each is refused
with exit 1 or 2 and a message naming the option or the quantity, never wrapped (2^64 - 1), never a crash or a
hang, never accepted. The command lines are complete but for the one bad value, so a refusal is the value's."""
import os
import subprocess

import pytest

BAD_COUNTS = ["-1", "nan", "1e30", "99999999999999999999999"]
BAD_REALS = ["nan", "inf", "-inf", "1e30"]


def _cases(tmp):
    m = "{model}"
    h = "{head}"
    out = os.path.join(tmp, "o")
    return [
        # (command with {} where the bad value goes, the values, a word the refusal must contain)
        (["roots", "--count", "{}", "--out", out + ".txt"], BAD_COUNTS, "count"),
        (["generate", m, "--head", h, "--roots", "{}", "--out", out + ".data"], BAD_COUNTS, "roots"),
        (["generate", m, "--head", h, "--seed", "{}", "--roots", "1000", "--out", out + ".data"], ["-1", "nan"], "seed"),
        (["generate", m, "--head", h, "--truncation", "{}", "--roots", "1000", "--out", out + ".data"], BAD_REALS,
         "truncation"),
        (["groom", "sample", "--seed", "{}", "--out", out + ".ply"], ["-1", "nan", "1e30"], "seed"),
        (["convert", "{hair}", out + ".ply", "--resample", "{}"], BAD_COUNTS + ["1048576"], "resample"),
        (["camera", "--width", "{}", "--out", out + ".json"], BAD_COUNTS + ["16384"], "width"),
        (["camera", "--fov", "{}", "--out", out + ".json"], BAD_REALS + ["0", "-10", "180"], "fov"),
        (["model", "set-beta-rejection", m, out + ".safetensors", "--max-share", "0.03", "--min-length", "{}"],
         BAD_REALS + ["-1"], "min_length"),
    ]


@pytest.fixture(scope="module")
def hair_file(tmp_path_factory, perm_cli):
    p = tmp_path_factory.mktemp("cli") / "h.ply"
    r = subprocess.run([perm_cli, "groom", "sample", "--seed", "2", "--out", str(p)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return str(p)


def test_bad_numbers_are_refused_by_name(tmp_path, perm_cli, assets_dir, hair_file):
    fill = {"model": str(assets_dir / "models" / "perm_compact.safetensors"), "head": str(assets_dir / "head"),
            "hair": hair_file}
    problems = []
    for args, values, word in _cases(str(tmp_path)):
        for v in values:
            cmd = [perm_cli] + [a.replace("{}", v).format(**fill) if "{" in a else a for a in args]
            try:
                r = subprocess.run(cmd, capture_output=True, text=True, timeout=120,
                                   env=dict(os.environ, OMP_NUM_THREADS="1"))
            except subprocess.TimeoutExpired:
                problems.append("%s %s: hung" % (args[0], v))
                continue
            text = r.stdout + r.stderr
            if not 0 < r.returncode < 128:  # 0: accepted; negative: killed by a signal
                problems.append("%s = %s: exit %d (accepted or crashed): %s" % (word, v, r.returncode, text[-200:]))
            elif word not in text and word.replace("_", "-") not in text:
                problems.append("%s = %s: the refusal does not name it: %s" % (word, v, text.strip()[-200:]))
            elif "18446744073709551615" in text:
                problems.append("%s = %s: wrapped to 2^64 - 1: %s" % (word, v, text.strip()[-200:]))
    assert not problems, "\n".join(problems)


def test_error_lines_are_utf8_with_bad_bytes_escaped(tmp_path, perm_cli):
    # The JSON parser quotes the partial UTF-8 sequence it stopped at; a file name in another script stays as it is.
    style = tmp_path / "bad_style.json"
    style.write_bytes(b'{"a":\xc3}')
    r = subprocess.run([perm_cli, "groom", "sample", "--style", str(style), "--out", str(tmp_path / "o.data")],
                       capture_output=True)
    assert r.returncode == 1
    line = r.stderr.decode("utf-8")  # raises if a raw byte got through
    assert line.startswith("perm: error: groom style JSON") and "\\xc3" in line, line
    missing = tmp_path / "\u00e9t\u00e9.json"
    r = subprocess.run([perm_cli, "groom", "sample", "--style", str(missing), "--out", str(tmp_path / "o.data")],
                       capture_output=True)
    assert r.returncode == 1 and str(missing) in r.stderr.decode("utf-8"), r.stderr
    assert not (tmp_path / "o.data").exists()
