# Scale table of docs/MODEL.md (how generate grows with work): the shipped compact model at N roots, in a fresh
# process per N: the first call (what a one-shot run pays), warm medians of 3 with a new beta (D and the decode)
# and a new theta and beta (every network), then the peak RSS. Usage: PYTHONPATH=build/python python3 scale_generate.py N
import resource, sys, time, numpy as np, perm
if len(sys.argv) != 2 or not sys.argv[1].isdigit() or not 1 <= int(sys.argv[1]) <= 1000000:
    sys.exit("usage: scale_generate.py N (roots, 1..1000000)")
n = int(sys.argv[1])
model = perm.Model.load(perm.default_model_path())
head = perm.default_head()
roots = np.ascontiguousarray(head.sample_roots(n, 0)[0], np.float32)
theta = model.sample_theta(1, truncation=0.7); beta = model.sample_beta(1, theta)
t0 = time.perf_counter(); model.generate(theta, beta, roots); first = 1000 * (time.perf_counter() - t0)
def med(fn, k=3):
    ts = []
    for i in range(k):
        t0 = time.perf_counter(); fn(i); ts.append(1000 * (time.perf_counter() - t0))
    return float(np.median(ts))
beta_ms = med(lambda i: model.generate(theta, beta + np.float32(0.01 * (i + 1)), roots))
all_ms = med(lambda i: model.generate(theta + np.float32(0.01 * (i + 1)), beta + np.float32(0.02 * (i + 1)), roots))
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print("scale: %8d roots  first %8.1f ms  warm new beta %8.1f ms  new theta+beta %8.1f ms  peak RSS %7.0f MB" % (n, first, beta_ms, all_ms, rss), flush=True)
