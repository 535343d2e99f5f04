// Peak memory of one inference M(θ, β, R): for each model, a fresh process builds it (the shipped compact
// model from its file, or a `paper` / `compact` / `tiny` model with random weights), runs one generate() at
// --roots roots and prints the peak RSS (VmHWM), the RSS before the generate, the wall time of the generate, and
// the bytes held by parameter gradients afterwards (0: inference allocated no gradient storage).
// Run: build/bin/perm_bench_model_memory [--model all|shipped|paper|compact|tiny] [--roots 10000]
//      [--dump FILE]  (writes the strand points and the texture of that one model, to compare builds bit for bit)
//      [--grad 1]     (generate in grad mode, keeping the activations a backward needs, as a fit does)
// "all" re-runs this executable once per model (a fresh process each, so no pool or page is shared).
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <string>
#include <vector>

#include "perm/model/perm.h"
#include "perm/model/perm_networks.h"
#include "perm/scalp.h"

using namespace perm;
using namespace perm::model;
using Clock = std::chrono::steady_clock;

namespace {

double status_mb(const char* key) {  // a "VmHWM:" / "VmRSS:" line of /proc/self/status, in MB
  std::ifstream in("/proc/self/status");
  std::string line;
  const std::string k(key);
  while (std::getline(in, line))
    if (line.rfind(k, 0) == 0) return std::atof(line.c_str() + k.size()) / 1024.0;
  return 0;
}

// Bytes of allocated Parameter::grad storage over G, F, D and E.
double grad_mb(PermModel& m) {
  double bytes = 0;
  auto add = [&](const std::vector<nn::NamedParameter>& ps) {
    for (const auto& p : ps) bytes += double(p.param->grad.numel()) * sizeof(float);
  };
  add(PermNetworks::guide(m).parameters());
  add(PermNetworks::superres(m).parameters());
  add(PermNetworks::residual(m).parameters());
  add(PermNetworks::encoder(m).parameters());
  return bytes / (1024.0 * 1024.0);
}

int run_one(const std::string& which, size_t n_roots, const std::string& dump, bool grad) {
  const std::string assets = PERM_ASSETS_DIR;
  const Head head = Head::load(assets + "/head");
  PermModel m = which == "shipped" ? PermModel::load(assets + "/models/perm_compact.safetensors")
                                   : PermModel(config_by_name(which));
  if (which != "shipped") m.init(7, StrandCodec::load(assets + "/models/codec.safetensors"));
  m.set_head(head);
  const RootSet roots = head.sample_roots(n_roots, 2);
  auto [theta, beta] = m.sample(3, 0.7f);  // may run M at the rejection rules' roots (the shipped model)
  m.invalidate();                           // so that the generate below runs every stage
  m.set_grad_enabled(grad);
  const double rss_before = status_mb("VmRSS:");
  const auto t0 = Clock::now();
  const PermOutput& o = m.generate(theta, beta, roots.positions.data(), roots.size());
  const double ms = std::chrono::duration<double, std::milli>(Clock::now() - t0).count();
  const double peak = status_mb("VmHWM:");
  std::printf("%-8s %s roots %zu: generate %8.1f ms, peak RSS %6.0f MB (RSS before generate %6.0f MB), "
              "gradient storage %6.1f MB, kept %zu\n",
              which.c_str(), grad ? "grad mode" : "inference", n_roots, ms, peak, rss_before, grad_mb(m), o.report.kept);
  if (!dump.empty()) {
    std::ofstream f(dump, std::ios::binary);
    f.write(reinterpret_cast<const char*>(o.strands.points.data()), std::streamsize(o.strands.points.size() * 4));
    f.write(reinterpret_cast<const char*>(o.texture.data()), std::streamsize(o.texture.numel() * 4));
    f.write(reinterpret_cast<const char*>(o.mask.data()), std::streamsize(o.mask.numel() * 4));
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  std::string which = "all", dump;
  bool grad = false;
  size_t roots = 10000;
  for (int i = 1; i + 1 < argc; i += 2) {
    const std::string a = argv[i];
    if (a == "--model") which = argv[i + 1];
    else if (a == "--roots") roots = size_t(std::max(1, std::atoi(argv[i + 1])));
    else if (a == "--dump") dump = argv[i + 1];
    else if (a == "--grad") grad = std::atoi(argv[i + 1]) != 0;
    else {
      std::fprintf(stderr, "usage: perm_bench_model_memory [--model all|shipped|paper|compact|tiny] [--roots N] [--dump FILE] [--grad 0|1]\n");
      return 2;
    }
  }
  if (which != "all") return run_one(which, roots, dump, grad);
  int rc = 0;
  for (const char* name : {"shipped", "paper"}) {
    std::fflush(stdout);
    const pid_t pid = fork();
    if (pid == 0) {
      const std::string r = std::to_string(roots);
      execl("/proc/self/exe", argv[0], "--model", name, "--roots", r.c_str(), "--grad", grad ? "1" : "0",
            static_cast<char*>(nullptr));
      std::perror("execl");
      _exit(127);
    }
    int st = 0;
    waitpid(pid, &st, 0);
    if (!WIFEXITED(st) || WEXITSTATUS(st) != 0) rc = 1;
  }
  return rc;
}
