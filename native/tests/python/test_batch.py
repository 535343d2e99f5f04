"""perm batch (perm.batch): the spec and its errors, shards, the manifest, a local run killed half-way and
resumed, and a real Dask cluster on 127.0.0.1 (a scheduler, two workers, one killed with SIGKILL mid-run) whose
outputs must be the local run's bytes. Small styles (200 roots, 16 points) keep the file near a minute."""
import hashlib
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import pytest

from perm import batch

REPO = pathlib.Path(__file__).resolve().parents[3]
SMALL = ["--roots", "200", "--points", "16", "--format", "data"]
N_STYLES = 40


def _env():
    env = dict(os.environ)
    py = os.environ.get("PYTHONPATH") or str(REPO / "build" / "python")
    env.update(PYTHONPATH=py, OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE",
               PERM_ASSETS_DIR=os.environ.get("PERM_ASSETS_DIR", str(REPO / "assets")))
    env.pop("SLURM_ARRAY_TASK_ID", None)
    return env


def _batch_cmd(*args):
    return [sys.executable, "-m", "perm.batch", *args]


def _run_batch(*args, timeout=120):
    p = subprocess.run(_batch_cmd(*args), env=_env(), capture_output=True, text=True, timeout=timeout)
    return p


def _manifest(out):
    lines = []
    for fn in sorted(os.listdir(out)):
        if fn.startswith("manifest") and fn.endswith(".jsonl"):
            with open(os.path.join(out, fn)) as f:
                lines += [json.loads(l) for l in f if l.strip()]
    return lines


def _digests(out):
    """{file name: sha256} of every output file (not the manifest or the spec copy)."""
    d = {}
    for fn in sorted(os.listdir(out)):
        if fn.startswith("style_"):
            d[fn] = hashlib.sha256(pathlib.Path(out, fn).read_bytes()).hexdigest()
    return d


def _stop(proc):
    """SIGKILL a process group started with start_new_session, and reap it."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait(timeout=10)


def _wait(what, predicate, timeout, procs=()):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        for p in procs:
            if p.poll() is not None:
                out = p.stdout.read() if p.stdout else ""
                pytest.fail("%s: process %s exited with %s before that:\n%s" % (what, p.args, p.returncode, out))
        time.sleep(0.1)
    pytest.fail("%s: not within %g s" % (what, timeout))


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """The reference: 40 styles on a local pool of two processes."""
    out = tmp_path_factory.mktemp("batch_local")
    p = _run_batch("--seeds", "0-%d" % (N_STYLES - 1), "--out", str(out), "--workers", "2", *SMALL)
    assert p.returncode == 0, "local batch failed:\n%s\n%s" % (p.stdout, p.stderr)
    return out, p


# ---- the spec ----
def _spec(tmp_path, **d):
    d.setdefault("out", str(tmp_path / "out"))
    d.setdefault("seeds", "0-3")
    return batch.Spec.from_dict(d, str(tmp_path))


@pytest.mark.parametrize("spec, message", [
    ({"seeds": "0-3", "colour": "red"}, "unknown key(s) colour"),
    ({"seeds": ""}, "'seeds' is required"),
    ({"seeds": "5-2"}, "range 5-2 runs backwards"),
    ({"seeds": "1,2,x"}, "expected A-B or a comma list"),
    ({"seeds": [1, 2, 1]}, "seed 1 appears twice"),
    ({"seeds": [-1]}, "0..2147483647"),
    ({"seeds": "0-3", "format": "abc"}, "format: expected one of ply, data, hair, obj"),
    ({"seeds": "0-3", "outputs": ["hair", "video"]}, "outputs: expected a non-empty list"),
    ({"seeds": "0-3", "roots": 0}, "roots: expected an integer in 1..1000000"),
    ({"seeds": "0-3", "points": 200}, "points: expected an integer in 4..100"),
    ({"seeds": "0-3", "truncation": "0.7"}, "truncation: expected a number"),
    ({"seeds": "0-3", "beta_rule": 1}, "beta_rule: expected true or false"),
    ({"seeds": "0-3", "grid": {"colour": [1]}}, "grid: unknown key 'colour'"),
    ({"seeds": "0-3", "grid": {"truncation": []}}, "grid: truncation: expected a non-empty list"),
    ({"seeds": "0-3", "outputs": ["blend"], "roots": 200}, "needs at least 1000 roots"),
    ({"seeds": "0-3", "outputs": ["render"], "grid": {"beta_seed": [7]}}, "beta_seed and root_seed"),
    ({"seeds": "0-3", "model": "missing.safetensors"}, "model: file not found"),
    ({"seeds": "0-3", "head": "."}, "not a head folder"),
    ({"seeds": "0-3", "render": {"samples": 8, "denoise": True}}, "render: expected"),
])
def test_bad_spec_names_the_key(tmp_path, spec, message):
    spec = dict(spec)
    spec.setdefault("out", str(tmp_path / "out"))
    with pytest.raises(batch.SpecError) as err:
        batch.Spec.from_dict(spec, str(tmp_path))
    assert message in str(err.value), "message %r lacks %r" % (str(err.value), message)


def test_bad_spec_file_exits_2_with_the_reason(tmp_path):
    bad = tmp_path / "spec.json"
    bad.write_text('{"seeds": "0-3", "out": "o",}')
    p = _run_batch(str(bad), timeout=60)
    assert p.returncode == 2 and "not valid JSON (line 1" in p.stderr, (p.returncode, p.stderr)
    p = _run_batch("--out", str(tmp_path / "o"), timeout=60)
    assert p.returncode == 2 and "give a spec file, or --seeds and --out" in p.stderr, p.stderr
    p = _run_batch("--seeds", "0-3", "--out", str(tmp_path / "o"), "--shard", "3/3", timeout=60)
    assert p.returncode == 2 and "0 <= I < N" in p.stderr, p.stderr


def test_spec_file_paths_are_relative_to_the_spec(tmp_path):
    (tmp_path / "jobs").mkdir()
    path = tmp_path / "jobs" / "spec.json"
    path.write_text(json.dumps({"out": "run1", "seeds": "0-2,7", "grid": {"truncation": [0.5, 1.0]}}))
    spec = batch.load_spec(str(path))
    assert spec.out == str(tmp_path / "jobs" / "run1")
    names = [s.name for s in batch.expand(spec)]
    assert names == ["style_%05d_psi%s" % (s, t) for s in (0, 1, 2, 7) for t in ("0.5", "1")]
    assert batch.load_spec(str(path), {"out": str(tmp_path / "elsewhere")}).out == str(tmp_path / "elsewhere")


def test_grid_styles_are_named_by_their_values_and_unique(tmp_path):
    spec = _spec(tmp_path, seeds="3-4", grid={"beta_seed": [9, 10], "roots": [500, 1000]})
    styles = batch.expand(spec)
    assert [s.name for s in styles][:4] == ["style_00003_b00009_n500", "style_00003_b00009_n1000",
                                            "style_00003_b00010_n500", "style_00003_b00010_n1000"]
    assert len({s.name for s in styles}) == len(styles) == 8
    assert styles[2].beta_seed == 10 and styles[2].seed == 3 and styles[2].roots == 500
    assert [s.index for s in styles] == list(range(8))


# ---- shards ----
@pytest.mark.parametrize("count", [1, 2, 3, 7, 64])
def test_shards_partition_the_spec(tmp_path, count):
    styles = batch.expand(_spec(tmp_path, seeds="0-102"))
    parts = [batch.shard(styles, i, count) for i in range(count)]
    names = [s.name for part in parts for s in part]
    assert sorted(names) == sorted(s.name for s in styles), "shards must cover every style exactly once"
    assert len(names) == len(set(names))
    assert max(map(len, parts)) - min(map(len, parts)) <= 1, "shards should be balanced"
    assert [s.name for s in batch.shard(styles, 0, count)] == [s.name for s in parts[0]], "deterministic"


def test_slurm_array_variables_give_the_shard():
    env = {"SLURM_ARRAY_TASK_ID": "4", "SLURM_ARRAY_TASK_COUNT": "10", "SLURM_ARRAY_TASK_MIN": "0"}
    assert batch.shard_from_env(env) == (4, 10)
    # --array=1-10: task ids from 1
    assert batch.shard_from_env({"SLURM_ARRAY_TASK_ID": "1", "SLURM_ARRAY_TASK_COUNT": "10",
                                 "SLURM_ARRAY_TASK_MIN": "1"}) == (0, 10)
    # --array=0-90:10
    assert batch.shard_from_env({"SLURM_ARRAY_TASK_ID": "30", "SLURM_ARRAY_TASK_COUNT": "10",
                                 "SLURM_ARRAY_TASK_MIN": "0", "SLURM_ARRAY_TASK_STEP": "10"}) == (3, 10)
    assert batch.shard_from_env({}) is None
    with pytest.raises(batch.SpecError, match="SLURM_ARRAY_TASK_COUNT"):
        batch.shard_from_env({"SLURM_ARRAY_TASK_ID": "3"})
    with pytest.raises(batch.SpecError, match="0 <= I < N"):
        batch.shard_from_env({"SLURM_ARRAY_TASK_ID": "12", "SLURM_ARRAY_TASK_COUNT": "10"})
    with pytest.raises(batch.SpecError, match="I/N"):
        batch.parse_shard("3 of 10")


# ---- files and the manifest ----
def test_write_atomic_replaces_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "a.bin"
    batch.write_atomic(str(path), b"first")
    batch.write_atomic(str(path), b"second")
    assert path.read_bytes() == b"second"
    assert os.listdir(tmp_path) == ["a.bin"], "temporary files left: %s" % os.listdir(tmp_path)


def test_manifest_ignores_a_torn_last_line(tmp_path):
    m = batch.Manifest(str(tmp_path / "manifest.jsonl"))
    m.append({"name": "style_00001", "params": {}})
    m.close()
    with open(tmp_path / "manifest.jsonl", "a") as f:
        f.write('{"name": "style_00002", "par')  # a run killed while writing
    assert list(batch.read_manifest(str(tmp_path))) == ["style_00001"]


def test_a_second_run_on_the_same_manifest_is_refused(tmp_path):
    first = batch.Manifest(str(tmp_path / "manifest.jsonl"))
    try:
        with pytest.raises(batch.SpecError, match="being written by another perm batch run"):
            batch.Manifest(str(tmp_path / "manifest.jsonl"))
    finally:
        first.close()
    batch.Manifest(str(tmp_path / "manifest.jsonl")).close()  # free again once the first run ends


# ---- runs ----
def test_local_run_writes_every_style_once(local_run):
    out, p = local_run
    recs = _manifest(out)
    names = sorted(r["name"] for r in recs)
    assert names == ["style_%05d" % s for s in range(N_STYLES)], "manifest: %s" % names
    for r in recs:
        data = (out / r["files"]["hair"]["file"]).read_bytes()
        assert hashlib.sha256(data).hexdigest() == r["files"]["hair"]["sha256"], r["name"]
        params = json.loads((out / r["files"]["params"]["file"]).read_text())
        assert params["theta_seed"] == params["beta_seed"] == r["params"]["seed"]
        assert params["roots_count"] == 200 and params["points"] == 16
    # one model load per worker process, not per style
    loads = {}
    for r in recs:
        loads.setdefault(r["worker"], []).append(r["timings"]["load_s"] > 0)
    assert len(loads) == 2 and all(sum(v) == 1 for v in loads.values()), loads
    assert "40 done, 0 skipped" in p.stdout and "0 failed" in p.stdout, p.stdout
    assert not [f for f in os.listdir(out) if ".tmp-" in f], "temporary files left behind"


def test_hair_matches_the_python_api(local_run):
    """The batch's hair is what perm.Model gives for the seed (the add-on's draw), whichever process ran it."""
    import numpy as np
    import perm
    out, _ = local_run
    model = perm.Model.load()
    head = perm.default_head()
    style = batch.expand(batch.Spec.from_dict({"out": str(out), "seeds": [17], "roots": 200, "points": 16}))[0]
    theta, beta = batch.latents(model, style)
    roots = head.sample_roots(200, 0)[0]
    pts, _ = model.generate_points(theta, beta, roots, 16, filter=True)
    got = perm.io.read_hair(str(out / "style_00017.data"))
    assert np.array_equal(np.asarray(got.points).reshape(200, 16, 3), pts)


def test_rerun_skips_everything_done(local_run, tmp_path):
    out, _ = local_run
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    p = _run_batch("--seeds", "0-%d" % (N_STYLES - 1), "--out", str(copy), "--workers", "1", *SMALL)
    assert p.returncode == 0 and "0 done, 40 skipped" in p.stdout, p.stdout + p.stderr
    # a changed parameter is a different style under the same name: made again (--limit: only the first)
    p = _run_batch("--seeds", "0-1", "--out", str(copy), "--workers", "1", "--roots", "300", "--points", "16",
                   "--format", "data", "--limit", "1")
    assert p.returncode == 0 and "1 done, 0 skipped" in p.stdout, p.stdout + p.stderr
    latest = batch.read_manifest(str(copy))
    assert latest["style_00000"]["params"]["roots"] == 300 and latest["style_00001"]["params"]["roots"] == 200


def test_killed_run_resumes_with_only_the_rest(local_run, tmp_path):
    """SIGKILL of the whole local batch half-way; the re-run makes only the styles the manifest lacks."""
    ref, _ = local_run
    out = tmp_path / "resume"
    n = 12
    args = ["--seeds", "0-%d" % (n - 1), "--out", str(out), "--workers", "1", *SMALL]
    proc = subprocess.Popen(_batch_cmd(*args), env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    try:
        _wait("half the styles in the manifest",
              lambda: out.is_dir() and os.path.exists(out / "manifest.jsonl") and len(_manifest(out)) >= n // 2,
              90, [proc])
    finally:
        _stop(proc)
    first = {r["name"] for r in _manifest(out)}
    assert n // 2 <= len(first) < n, "the kill came too late to test a resume (%d done)" % len(first)
    p = _run_batch(*args)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "%d done, %d skipped" % (n - len(first), len(first)) in p.stdout, p.stdout
    names = [r["name"] for r in _manifest(out)]
    assert sorted(names) == ["style_%05d" % s for s in range(n)], "each style exactly once: %s" % sorted(names)
    ref_digests = _digests(ref)
    for fn, digest in _digests(out).items():
        assert digest == ref_digests[fn], "%s differs from the reference run's" % fn


def test_a_killed_pool_process_costs_only_its_styles(local_run, tmp_path):
    """SIGKILL of one process of the local pool: the pool is rebuilt and only the unfinished styles run again."""
    ref, _ = local_run
    out = tmp_path / "pool"
    n = 8
    proc = subprocess.Popen(_batch_cmd("--seeds", "0-%d" % (n - 1), "--out", str(out), "--workers", "2", *SMALL),
                            env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        recs = _wait("3 styles in the manifest",
                     lambda: (out / "manifest.jsonl").exists() and len(_manifest(out)) >= 3 and _manifest(out),
                     90, [proc])
        os.kill(int(recs[-1]["worker"].rsplit(":", 1)[1]), signal.SIGKILL)
        text, _ = proc.communicate(timeout=90)
    finally:
        _stop(proc)
    assert proc.returncode == 0, text
    recs = _manifest(out)
    assert sorted(r["name"] for r in recs) == ["style_%05d" % s for s in range(n)], "each style exactly once"
    assert any(r["attempts"] == 2 for r in recs), "no style was rerun after the kill: %s" % text
    assert sum(r["attempts"] == 2 for r in recs) <= 2, "only the styles in flight (one per process) run again"
    ref_digests = _digests(ref)
    assert all(ref_digests[fn] == d for fn, d in _digests(out).items())


def test_shard_runs_compose(local_run, tmp_path):
    ref, _ = local_run
    out = tmp_path / "shards"
    for i in range(2):
        p = _run_batch("--seeds", "0-4", "--out", str(out), "--workers", "1", "--shard", "%d/2" % i, *SMALL)
        assert p.returncode == 0 and "shard %d/2, %d styles" % (i, 3 - i) in p.stdout, p.stdout + p.stderr
    assert sorted(f for f in os.listdir(out) if f.startswith("manifest")) == [
        "manifest.shard-%04d-of-0002.jsonl" % i for i in range(2)]
    p = _run_batch("--seeds", "0-4", "--out", str(out), "--workers", "1", *SMALL)
    assert "0 done, 5 skipped" in p.stdout, "an unsharded run must see the shards' manifests:\n" + p.stdout
    ref_digests = _digests(ref)
    assert all(ref_digests[fn] == d for fn, d in _digests(out).items())


def test_kernels_pins_the_kernel_set_of_every_worker(tmp_path):
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"out": "o", "seeds": [5], "roots": 200, "points": 16, "kernels": "x86-64-v2"}))
    p = _run_batch(str(spec), "--workers", "1")
    assert p.returncode == 0, p.stdout + p.stderr
    (rec,) = _manifest(tmp_path / "o")
    assert rec["kernel_isa"] == "x86-64-v2", rec


def test_a_failing_style_is_named_and_the_exit_status_is_1(tmp_path):
    """A spec that names a model file the workers cannot read: every style fails with the reason, exit 1."""
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a model")
    p = _run_batch("--seeds", "0-1", "--out", str(tmp_path / "o"), "--workers", "1", "--retries", "0",
                   "--model", str(bad), *SMALL)
    assert p.returncode == 1, p.stdout + p.stderr
    assert "FAILED style_00000: ValueError" in p.stdout and "FAILED style_00001" in p.stdout, p.stdout
    assert "0 done, 0 skipped, 2 failed" in p.stdout, p.stdout


# ---- Dask ----
def _dask(*args, log):
    return subprocess.Popen([sys.executable, "-m", "dask", *args], env=_env(), stdout=log, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)


def test_dask_cluster_with_a_worker_killed_mid_run(local_run, tmp_path):
    try:
        import distributed  # noqa: F401
    except ImportError:
        pytest.fail("Dask is missing: install python3-distributed (bash native/scripts/install_deps.sh --tests)")
    ref, _ = local_run
    out = tmp_path / "dask"
    sched_file = tmp_path / "scheduler.json"
    procs = []
    logs = []

    def log(name):
        f = open(tmp_path / (name + ".log"), "w+")
        logs.append((name, f))
        return f

    try:
        sched = _dask("scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--no-show",
                      "--scheduler-file", str(sched_file), log=log("scheduler"))
        procs.append(sched)
        _wait("the scheduler file", lambda: sched_file.exists() and sched_file.stat().st_size > 0, 30, [sched])
        address = json.loads(sched_file.read_text())["address"]
        workers = {}
        for i in range(2):
            w = _dask("worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard", "--host", "127.0.0.1",
                      "--name", "w%d" % i, "--local-directory", str(tmp_path / ("w%d" % i)), log=log("worker%d" % i))
            procs.append(w)
            workers[w.pid] = w
        # The client reports the workers it finds at start: let both register first (a loaded machine is slow to).
        _wait("both workers registered",
              lambda: all("Registered to" in (tmp_path / ("worker%d.log" % i)).read_text() for i in range(2)), 60, procs)
        client = subprocess.Popen(_batch_cmd("--seeds", "0-%d" % (N_STYLES - 1), "--out", str(out),
                                             "--scheduler", address, *SMALL),
                                  env=_env(), stdout=log("client"), stderr=subprocess.STDOUT, text=True,
                                  start_new_session=True)
        procs.append(client)

        def both_busy():
            recs = _manifest(out) if (out / "manifest.jsonl").exists() else []
            pids = {int(r["worker"].rsplit(":", 1)[1]) for r in recs}
            return recs if len(recs) >= 8 and set(workers) <= pids else None

        recs = _wait("8 styles done by both workers", both_busy, 60, [client])
        victim = int(recs[-1]["worker"].rsplit(":", 1)[1])  # it is busy with its next style
        os.kill(victim, signal.SIGKILL)
        workers[victim].wait(timeout=10)
        done_before = len(_manifest(out))
        assert done_before < N_STYLES - 4, "the kill came too late (%d done)" % done_before
        client.wait(timeout=90)
        client_log = dict(logs)["client"]
        client_log.seek(0)
        text = client_log.read()
        assert client.returncode == 0, "the Dask batch failed:\n" + text
    finally:
        for p in reversed(procs):
            _stop(p)
        for _, f in logs:
            f.close()

    recs = _manifest(out)
    names = [r["name"] for r in recs]
    assert sorted(names) == ["style_%05d" % s for s in range(N_STYLES)], "each style exactly once: %s" % names
    survivor = [pid for pid in workers if pid != victim][0]
    retried = [r for r in recs if r.get("worker_deaths", 0) >= 1]
    assert retried, "no style records a worker death: the killed worker's style was not retried"
    assert all(r["worker"].endswith(":%d" % survivor) for r in retried), retried
    assert any(r["worker"].endswith(":%d" % victim) for r in recs), "the victim's finished styles must be kept"
    ref_digests, digests = _digests(ref), _digests(out)
    assert set(digests) == set(ref_digests)
    diff = [fn for fn in digests if digests[fn] != ref_digests[fn]]
    assert not diff, "Dask outputs differ from the local run's: %s" % diff
    assert "Dask scheduler %s, 2 workers" % address in text, text
    assert "40 done, 0 skipped" in text and "retried after a failure" in text, text


# ---- Blender ----
@pytest.mark.skipif(shutil.which("blender") is None, reason="Blender not installed")
def test_blend_output_holds_the_same_hair(tmp_path):
    """One style with a .blend: Blender runs the add-on's batch.py on the worker; the hair it exported from
    the saved scene is our hair file's bytes."""
    out = tmp_path / "blend"
    p = _run_batch("--seeds", "3", "--out", str(out), "--workers", "1", "--roots", "1000", "--points", "8",
                   "--format", "ply", "--outputs", "hair,blend", timeout=240)
    assert p.returncode == 0, p.stdout + p.stderr
    (rec,) = _manifest(out)
    assert (out / "style_00003.blend").stat().st_size > 0
    assert rec["files"]["blend"]["hair_matches"], "the .blend's hair differs from style_00003.ply"
    assert sorted(os.listdir(out)) == ["manifest.jsonl", "spec.json", "style_00003.blend", "style_00003.ply"]
