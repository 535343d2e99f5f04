"""A small seeded fuzzer for the Python-side readers (issue 30): a mutator over valid seed inputs and a harness
that runs a reader on each mutant in a forked child under an address-space limit and a per-case time limit.

The contract a target states is: for every input it returns normally or raises one of `allowed` (the
documented error types), with a non-empty message (starting with `prefix` when one is given). Anything else
is a failure: another exception type (TypeError, RecursionError, MemoryError, OverflowError...), an empty or
anonymous message, a case that runs longer than `case_seconds`, or the child dying (a crash, or the memory
limit hit outside Python). Failing inputs are written to `out_dir` so they can be replayed.

Budget: PERM_PY_FUZZ_SECONDS seconds per target when set, else 12 when CI=true, else 3; at least
`min_cases` cases whatever the budget. The mutant sequence depends only on the seed, so a failure found
with a budget reproduces with the same seed and at least as many cases.

Also used by addon/tests/test_core.py (imported by path).
"""
from __future__ import annotations

import json
import os
import random
import resource
import signal
import struct
import sys
import time
import traceback

HUGE_INTS = (0x7FFFFFFF, 0x80000000, 0xFFFFFFFF, 0xFFFFFFF0, 1 << 31, 1 << 32, 1 << 40, 1 << 62, (1 << 63) - 1,
             (1 << 64) - 1)
HUGE_TEXT = (b"4294967295", b"9223372036854775807", b"18446744073709551616", b"1" + b"0" * 400, b"-1", b"-0",
             b"1e308", b"1e999", b"-1e999", b"NaN", b"Infinity", b"0.5", b"2147483648", b"null", b"true", b"[]",
             b"{}", b'""')


def budget_seconds() -> float:
    if os.environ.get("PERM_PY_FUZZ_SECONDS"):
        return float(os.environ["PERM_PY_FUZZ_SECONDS"])
    return 12.0 if os.environ.get("CI") == "true" else 3.0


# ---- mutations ----------------------------------------------------------------------------------------------

def _flip_bits(rng, b):
    for _ in range(rng.randint(1, 4)):
        if b:
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)


def _set_bytes(rng, b):
    for _ in range(rng.randint(1, 4)):
        if b:
            b[rng.randrange(len(b))] = rng.choice((0, 0xFF, 0x7F, 0x80, rng.randrange(256)))


def _truncate(rng, b):
    if b:
        del b[rng.randrange(len(b)):]


def _cut_middle(rng, b):
    if len(b) > 2:
        i = rng.randrange(len(b))
        del b[i:i + rng.randint(1, max(1, len(b) // 8))]


def _huge_binary_int(rng, b):
    # A length / count / offset field overwritten with a huge value, in either width and byte order.
    v = rng.choice(HUGE_INTS)
    fmt = rng.choice(("<I", ">I", "<Q", ">Q"))
    raw = struct.pack(fmt, v & (0xFFFFFFFF if fmt[1] == "I" else 0xFFFFFFFFFFFFFFFF))
    i = rng.randrange(len(b) + 1)
    b[i:i + len(raw)] = raw


def _huge_text_int(rng, b):
    # A run of digits in a text format replaced by a huge / special number.
    digits = [i for i in range(len(b)) if 0x30 <= b[i] <= 0x39]
    if not digits:
        return _huge_binary_int(rng, b)
    i = rng.choice(digits)
    j = i
    while j < len(b) and (0x30 <= b[j] <= 0x39 or b[j] in b".eE-+"):
        j += 1
    while i > 0 and 0x30 <= b[i - 1] <= 0x39:
        i -= 1
    b[i:j] = rng.choice(HUGE_TEXT)


def _duplicate(rng, b):
    if b:
        i = rng.randrange(len(b))
        chunk = b[i:i + rng.randint(1, 64)]
        b[rng.randrange(len(b) + 1):0] = chunk * rng.randint(1, 16)


def _nest(rng, b):
    # Deep nesting at a random point: brackets for JSON, a run of one pickle opcode for pickles.
    depth = rng.choice((50, 1000, 5000, 100000))
    opener = rng.choice((b"[", b"{\"a\":", b"(", b"]", b"}", b"(((", b"\x28", b"\x5d", b"\x7d"))
    i = rng.randrange(len(b) + 1)
    b[i:i] = opener * (depth // len(opener) + 1)


def _splice(rng, b, seeds):
    other = rng.choice(seeds)
    if other:
        i, j = rng.randrange(len(b) + 1), rng.randrange(len(other))
        b[i:] = other[j:]


MUTATORS = (_flip_bits, _set_bytes, _truncate, _cut_middle, _huge_binary_int, _huge_text_int, _duplicate, _nest)


def mutate(rng: random.Random, data: bytes, seeds=()) -> bytes:
    """1 to 3 random mutations of `data` (seeded by rng)."""
    b = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        if seeds and rng.random() < 0.08:
            _splice(rng, b, seeds)
        else:
            rng.choice(MUTATORS)(rng, b)
    return bytes(b)


WEIRD_VALUES = (None, True, False, 0, -1, 1, 2 ** 31, 2 ** 63, -2 ** 63, 10 ** 400, -10 ** 400, 1e308, -1e308,
                1e-320, 0.5, "", "x", "nan", "inf", "1e999", [], {}, [[]], [None], [1, "a"], [10 ** 400],
                {"": None}, [0.0] * 600)


def mutate_tree(rng: random.Random, value, depth=0):
    """A structural JSON mutant: some nodes replaced by weird values, deep nests, or dropped keys."""
    r = rng.random()
    if depth > 0 and r < 0.06:
        return rng.choice(WEIRD_VALUES)
    if depth > 0 and r < 0.08:
        v = rng.choice(WEIRD_VALUES)
        for _ in range(rng.choice((2, 20, 200))):
            v = [v] if rng.random() < 0.5 else {"k": v}
        return v
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if rng.random() < 0.05:
                continue  # a missing key
            out[k] = mutate_tree(rng, v, depth + 1)
        if rng.random() < 0.05:
            out[rng.choice(("extra", "", "\u0000", "x" * 300))] = rng.choice(WEIRD_VALUES)
        return out
    if isinstance(value, list):
        if value and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value):
            out = list(value)
            for _ in range(rng.randint(0, 2)):
                if out:
                    out[rng.randrange(len(out))] = rng.choice(WEIRD_VALUES)
            if rng.random() < 0.1:
                out = out[: rng.randrange(len(out) + 1)]
            return out
        return [mutate_tree(rng, v, depth + 1) for v in value]
    return value


def json_mutant(rng: random.Random, seeds) -> bytes:
    """Half byte-level mutants of a seed's text, half structural mutants (re-encoded, maybe with NaN)."""
    text = rng.choice(seeds)
    if rng.random() < 0.5:
        return mutate(rng, text, seeds)
    try:
        tree = json.loads(text)
    except ValueError:
        return mutate(rng, text, seeds)
    return json.dumps(mutate_tree(rng, tree)).encode()


# ---- the harness --------------------------------------------------------------------------------------------

class CaseTimeout(BaseException):
    """Raised in the child when one case runs past its time (a BaseException: readers' `except Exception`
    must not swallow it)."""


def _vm_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")


def _child(target, make_input, allowed, prefix, cases_min, seconds, case_seconds, seed, extra_mb, out_dir,
           result_path):
    # Address space: what the process already maps plus extra_mb, so that any large allocation fails as a
    # MemoryError (or kills the child) instead of succeeding lazily.
    limit = _vm_bytes() + (extra_mb << 20)
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))

    def on_alarm(signum, frame):
        raise CaseTimeout()
    signal.signal(signal.SIGALRM, on_alarm)
    rng = random.Random(seed)
    current_path = os.path.join(out_dir, "fuzz_current_%d.bin" % seed)
    failures, n, slowest = [], 0, 0.0
    start = time.monotonic()
    while n < cases_min or time.monotonic() - start < seconds:
        data = make_input(rng)
        n += 1
        with open(current_path, "wb") as f:  # what the child was reading, if it dies
            f.write(data)
        why = None
        t0 = time.monotonic()
        signal.setitimer(signal.ITIMER_REAL, case_seconds)
        try:
            target(data)
        except CaseTimeout:
            why = "ran past %.1f s" % case_seconds
        except BaseException as e:  # noqa: B902 - the contract is checked here
            signal.setitimer(signal.ITIMER_REAL, 0)
            msg = str(e)
            if not isinstance(e, allowed):
                tb = traceback.format_exception(type(e), e, e.__traceback__)
                why = "raised %s: %.300s\n%s" % (type(e).__name__, msg, "".join(tb[-3:]))
            elif not msg.strip():
                why = "raised %s with an empty message" % type(e).__name__
            elif prefix and not msg.startswith(prefix):
                why = "raised %s without naming the input (%r): %.300s" % (type(e).__name__, prefix, msg)
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
        dt = time.monotonic() - t0
        slowest = max(slowest, dt)
        if why is None and dt > case_seconds:  # a case stuck in C code cannot be interrupted, only timed
            why = "took %.1f s (limit %.1f s)" % (dt, case_seconds)
        if why:
            path = os.path.join(out_dir, "fuzz_case_%d_%d.bin" % (seed, n))
            with open(path, "wb") as f:
                f.write(data)
            failures.append({"case": n, "why": why, "input": path})
            if len(failures) >= 5:
                break
    with open(result_path, "w") as f:
        json.dump({"cases": n, "failures": failures, "slowest": slowest}, f)


def run(target, make_input, allowed, out_dir, prefix=None, seed=0, cases_min=200, seconds=None, case_seconds=5.0,
        extra_mb=1024):
    """Fuzz `target(bytes)` on `make_input(rng)` mutants in a forked child. Returns {cases, failures, slowest};
    failures are dicts {case, why, input (the saved file)}. The child's death is reported as a failure."""
    seconds = budget_seconds() if seconds is None else seconds
    os.makedirs(out_dir, exist_ok=True)
    result_path = os.path.join(out_dir, "fuzz_result_%d.json" % seed)
    if os.path.exists(result_path):
        os.remove(result_path)
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        code = 0
        try:
            _child(target, make_input, tuple(allowed), prefix, cases_min, seconds, case_seconds, seed, extra_mb,
                   out_dir, result_path)
        except BaseException:  # noqa: B902
            traceback.print_exc()
            code = 3
        finally:
            os._exit(code)
    deadline = time.monotonic() + seconds + cases_min * case_seconds + 60
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            return {"cases": 0, "slowest": 0.0, "failures": [{"case": -1, "why": "the fuzz child hung", "input": ""}]}
        time.sleep(0.05)
    if status != 0 or not os.path.exists(result_path):
        return {"cases": 0, "slowest": 0.0,
                "failures": [{"case": -1, "why": "the fuzz child died (wait status %d)" % status,
                              "input": os.path.join(out_dir, "fuzz_current_%d.bin" % seed)}]}
    with open(result_path) as f:
        return json.load(f)


def report(result) -> str:
    return "%d cases, slowest %.2f s; failures:\n%s" % (
        result["cases"], result["slowest"],
        "\n".join("  case %d: %s (input: %s)" % (f["case"], f["why"], f["input"]) for f in result["failures"]))
