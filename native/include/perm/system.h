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
  std::vector<std::string> cpu_features;  // of sse4.2 avx avx2 fma avx512f avx512bw avx512cd avx512dq avx512vl
  int max_threads = 1;                  // OpenMP threads a parallel region would use
};

SystemInfo system_info();

// Use the kernel set named (one of SystemInfo::kernel_isas) from now on, for comparisons and benchmarks;
// throws std::invalid_argument naming the sets this CPU can run. Not thread-safe: call it between
// computations. The environment variable PERM_ISA does the same at start-up.
void set_kernel_isa(const std::string& isa);

// One line per field, as `perm info --system` prints it.
std::string describe_system(const SystemInfo& info);

}  // namespace perm
