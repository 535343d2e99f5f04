// How OpenMP waits and how many threads it starts in our processes (perm/system.h): passive waits, and no more
// threads than the CPUs this process may use. Linux specifics (sched_getaffinity, cgroup v2 cpu.max,
// /proc/self/exe); elsewhere the functions report "unknown" and change nothing.
#include <cerrno>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <mutex>
#include <sstream>
#include <string>

#include "perm/system.h"

#ifdef _OPENMP
#include <omp.h>
#endif
#if defined(__linux__)
#include <fcntl.h>
#include <sched.h>
#include <unistd.h>
#endif

namespace perm {

int cpus_from_cgroup_max(const std::string& text) {
  // cgroup v2 cpu.max: "<quota> <period>" in microseconds, or "max <period>" (no limit).
  std::istringstream in(text);
  std::string quota;
  long long period = 0;
  if (!(in >> quota >> period) || period <= 0 || quota == "max") return 0;
  char* end = nullptr;
  errno = 0;
  const long long q = std::strtoll(quota.c_str(), &end, 10);
  if (errno || end == quota.c_str() || *end || q <= 0) return 0;
  const long long cpus = (q + period - 1) / period;  // 1.5 CPUs of quota: 2 threads, each busy 75 %
  return cpus > 4096 ? 4096 : int(cpus);
}

int affinity_cpus() {
#if defined(__linux__)
  cpu_set_t set;
  CPU_ZERO(&set);
  if (sched_getaffinity(0, sizeof(set), &set) == 0) {
    const int n = CPU_COUNT(&set);
    if (n > 0) return n;
  }
  const long online = sysconf(_SC_NPROCESSORS_ONLN);
  return online > 0 ? int(online) : 1;
#else
  return 1;
#endif
}

int usable_cpus() {
  int n = affinity_cpus();
#if defined(__linux__)
  // The cgroup of this process (v2: one line "0::/path"); its cpu.max, when the controller is there.
  std::ifstream cg("/proc/self/cgroup");
  std::string line, path;
  while (std::getline(cg, line))
    if (line.rfind("0::", 0) == 0) path = line.substr(3);
  if (!path.empty()) {
    std::ifstream f("/sys/fs/cgroup" + path + "/cpu.max");
    std::string text;
    if (std::getline(f, text)) {
      const int q = cpus_from_cgroup_max(text);
      if (q > 0 && q < n) n = q;
    }
  }
#endif
  return n;
}

long long omp_spin_count() {
#if defined(_OPENMP) && defined(__linux__)
  // libgomp keeps its spin count to itself; omp_display_env(verbose) prints it as GOMP_SPINCOUNT (and prints
  // OMP_WAIT_POLICY = 'PASSIVE' even when it spins by default, so that line says nothing). Captured from
  // stderr through a pipe whose write end never blocks (a longer display is cut, not hung on).
  static std::mutex mutex;
  std::lock_guard<std::mutex> lock(mutex);
  int fds[2];
  if (pipe(fds) != 0) return -1;
  (void)fcntl(fds[1], F_SETFL, O_NONBLOCK);
  std::fflush(stderr);
  const int saved = dup(2);
  if (saved < 0 || dup2(fds[1], 2) < 0) {
    if (saved >= 0) close(saved);
    close(fds[0]);
    close(fds[1]);
    return -1;
  }
  omp_display_env(1);
  std::fflush(stderr);
  dup2(saved, 2);
  close(saved);
  close(fds[1]);
  std::string text;
  char buf[4096];
  for (ssize_t k; (k = read(fds[0], buf, sizeof(buf))) > 0;) text.append(buf, size_t(k));
  close(fds[0]);
  const char* key = "GOMP_SPINCOUNT = '";
  const size_t at = text.find(key);
  if (at == std::string::npos) return -1;
  return std::strtoll(text.c_str() + at + std::strlen(key), nullptr, 10);
#else
  return -1;
#endif
}

void exec_with_omp_defaults(char** argv) {
#if defined(__linux__)
  // libgomp reads its environment once, when it is loaded: before main() for an executable linked against it,
  // so a setenv() here is too late (its spin count stays 300 000, ~3 ms of spinning per wait, checked with
  // omp_display_env). Spinning threads take the CPU from preempted ones: under a competing load the compact
  // model's β update took 903 ms instead of 126 ms with passive waits. So the defaults go into the
  // environment and the program starts again, once: the new process finds both set and goes on.
  if (!argv || !argv[0]) return;
  bool changed = false;
  if (!std::getenv("OMP_WAIT_POLICY")) {
    setenv("OMP_WAIT_POLICY", "PASSIVE", 0);
    changed = true;
  }
  if (!std::getenv("OMP_NUM_THREADS")) {
    // libgomp starts one thread per CPU of the affinity mask but ignores a cgroup CPU quota (containers).
    const int n = usable_cpus();
    if (n < affinity_cpus()) {
      setenv("OMP_NUM_THREADS", std::to_string(n).c_str(), 0);
      changed = true;
    }
  }
  if (!changed) return;
  execv("/proc/self/exe", argv);
  // The exec failed (no /proc, the binary replaced): go on with libgomp's defaults; results are the same.
#else
  (void)argv;
#endif
}

}  // namespace perm
