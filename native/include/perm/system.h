// What this build of the library is and what it runs on: the instruction set of its hot kernels (chosen at
// run time from the CPU), how it was compiled, the CPU's features and the thread count. `perm info --system`
// prints it; the add-on shows it in its preferences.
#pragma once

#include <string>
#include <vector>

namespace perm {

struct SystemInfo {
  std::string kernel_isa;               // the kernel set in use: "x86-64-v4", "x86-64-v3", "x86-64-v2", "generic"
  std::vector<std::string> kernel_isas; // the sets this build holds that this CPU can run, best first
  std::string build_arch;               // "portable" (baseline x86-64-v2 + dispatched kernels) or "native"
  std::string compiler;                 // e.g. "GCC 12.2.0"
  std::string cpu_vendor;               // e.g. "AuthenticAMD" (empty off x86)
  std::vector<std::string> cpu_features;  // of sse4.2 avx avx2 fma avx512f avx512bw avx512cd avx512dq avx512vl avx512bf16
  bool bf16 = false;                    // bfloat16 convolutions available (AVX512-BF16 with the x86-64-v4 set)
  int max_threads = 1;                  // OpenMP threads a parallel region would use
  int usable_cpus = 1;                  // CPUs this process may use (usable_cpus())
  long long omp_spin_count = -1;        // omp_spin_count(): 0 = passive waits, -1 = unknown
};

// This build and the CPU: {'kernel_isa': the kernel set in use ('x86-64-v4' AVX-512, 'x86-64-v3' AVX2+FMA, 'x86-64-v2'
// SSE4.2, 'generic'), 'kernel_isas': the sets this CPU can run, 'build_arch': 'portable' or 'native' (-march=native:
// runs on the build machine's CPU only), 'compiler', 'cpu_vendor', 'cpu_features', 'max_threads', 'usable_cpus' (the
// affinity mask capped by a cgroup CPU quota), 'omp_spin_count' (libgomp's spins before an idle thread sleeps: 0 =
// passive waits, -1 = unknown), 'bf16' (bfloat16 convolutions available: PermModel.residual_bf16 takes effect),
// 'text': all of it as `perm info --system` prints it}.
SystemInfo system_info();

// Use the kernel set named (one of the system info's kernel_isas) from now on, for comparisons and benchmarks;
// the error (std::invalid_argument, ValueError in Python) names the sets this CPU can run. Not thread-safe: call
// it between computations. The environment variable PERM_ISA does the same at start-up.
void set_kernel_isa(const std::string& isa);

// ---- OpenMP in our processes (cpu/omp_env.cpp) ----
// CPUs in this process's affinity mask (sched_getaffinity), capped by its cgroup v2 CPU quota (cpu.max,
// rounded up); at least 1. libgomp's default thread count is the affinity mask alone.
int usable_cpus();
int affinity_cpus();
// cgroup v2 cpu.max text ("<quota> <period>" in µs, or "max <period>") -> CPUs (quota / period rounded up);
// 0 for no limit or text that is not that.
int cpus_from_cgroup_max(const std::string& text);
// How many times an idle OpenMP thread spins before it sleeps, as libgomp parsed its environment at load
// (GOMP_SPINCOUNT): 0 with OMP_WAIT_POLICY=PASSIVE, 300 000 by default (~3 ms), 3e10 with ACTIVE; -1 when it
// cannot be told (another OpenMP runtime, no OpenMP).
long long omp_spin_count();
// For executables, first thing in main(): when OMP_WAIT_POLICY is unset, sets it to PASSIVE (and
// OMP_NUM_THREADS to usable_cpus() when that is below the affinity mask and it is unset) and starts the
// program again (execv of /proc/self/exe, same arguments), because libgomp reads these once, before main().
// Returns when nothing needed changing, or when the exec failed (libgomp's defaults then, same results).
// An explicit OMP_WAIT_POLICY (any value) is left alone.
void exec_with_omp_defaults(char** argv);

// One line per field, as `perm info --system` prints it.
std::string describe_system(const SystemInfo& info);


// Bound in Python only (native/python/src), documented here:
// Python perm.write_text_atomic: write_file_atomic for a str (written as UTF-8).

}  // namespace perm
