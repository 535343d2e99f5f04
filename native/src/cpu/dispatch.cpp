// Run-time choice of the kernel set (kernels.h) from the CPU: cpuid for the instruction sets, xgetbv for the
// operating system's support of the AVX / AVX-512 register state (a CPU with AVX-512 under an OS that does
// not save zmm registers must not use it).
#include <atomic>
#include <cstdlib>
#include <stdexcept>
#include <string>
#include <vector>

#include "kernels.h"
#include "perm/system.h"

// PERM_KERNELS_GENERIC_ONLY: builds with only kernels_generic.cpp (the fuzzers) use it on every CPU.
#if (defined(__x86_64__) || defined(_M_X64)) && !defined(PERM_KERNELS_GENERIC_ONLY)
#define PERM_X86_64 1
#if defined(_MSC_VER)
#include <immintrin.h>
#include <intrin.h>
#else
#include <cpuid.h>
#endif
#endif

#ifdef _OPENMP
#include <omp.h>
#endif

namespace perm::cpu {

#ifdef PERM_X86_64
namespace x86_64_v2 { extern const KernelTable table; }
namespace x86_64_v3 { extern const KernelTable table; }
namespace x86_64_v4 { extern const KernelTable table; }
#ifdef PERM_HAVE_BF16_KERNELS
namespace x86_64_v4_bf16 { extern const Bf16KernelTable bf16_table; }
#endif
#else
namespace generic { extern const KernelTable table; }
#endif

namespace {

struct CpuFeatures {
  std::string vendor;
  bool sse3 = false, ssse3 = false, sse41 = false, sse42 = false, popcnt = false, cx16 = false, lahf = false;
  bool avx = false, avx2 = false, fma = false, f16c = false, bmi1 = false, bmi2 = false, lzcnt = false,
       movbe = false;
  bool avx512f = false, avx512bw = false, avx512cd = false, avx512dq = false, avx512vl = false;
  bool avx512bf16 = false;
};

#ifdef PERM_X86_64
void cpuid(unsigned leaf, unsigned sub, unsigned r[4]) {
#if defined(_MSC_VER)
  int v[4];
  __cpuidex(v, int(leaf), int(sub));
  for (int i = 0; i < 4; ++i) r[i] = unsigned(v[i]);
#else
  __cpuid_count(leaf, sub, r[0], r[1], r[2], r[3]);
#endif
}

unsigned long long xgetbv0() {
#if defined(_MSC_VER)
  return _xgetbv(0);
#else
  unsigned lo, hi;
  __asm__ volatile("xgetbv" : "=a"(lo), "=d"(hi) : "c"(0));
  return (static_cast<unsigned long long>(hi) << 32) | lo;
#endif
}

CpuFeatures detect() {
  CpuFeatures f;
  unsigned r[4];
  cpuid(0, 0, r);
  const unsigned max_leaf = r[0];
  char vendor[13] = {};
  for (int i = 0; i < 4; ++i) {
    vendor[i] = char(r[1] >> (8 * i));
    vendor[4 + i] = char(r[3] >> (8 * i));
    vendor[8 + i] = char(r[2] >> (8 * i));
  }
  f.vendor = vendor;
  cpuid(1, 0, r);
  const unsigned ecx1 = r[2];
  f.sse3 = ecx1 & (1u << 0);
  f.ssse3 = ecx1 & (1u << 9);
  f.fma = ecx1 & (1u << 12);
  f.cx16 = ecx1 & (1u << 13);
  f.sse41 = ecx1 & (1u << 19);
  f.sse42 = ecx1 & (1u << 20);
  f.movbe = ecx1 & (1u << 22);
  f.popcnt = ecx1 & (1u << 23);
  const bool osxsave = ecx1 & (1u << 27);
  f.avx = ecx1 & (1u << 28);
  f.f16c = ecx1 & (1u << 29);
  // The OS saves xmm+ymm state (XCR0 bits 1, 2) and, for AVX-512, opmask+zmm state (bits 5, 6, 7).
  const unsigned long long xcr0 = osxsave ? xgetbv0() : 0;
  const bool os_ymm = (xcr0 & 0x6) == 0x6, os_zmm = (xcr0 & 0xe6) == 0xe6;
  f.avx = f.avx && os_ymm;
  f.fma = f.fma && os_ymm;
  f.f16c = f.f16c && os_ymm;
  if (max_leaf >= 7) {
    cpuid(7, 0, r);
    const unsigned ebx7 = r[1];
    f.bmi1 = ebx7 & (1u << 3);
    f.avx2 = (ebx7 & (1u << 5)) && os_ymm;
    f.bmi2 = ebx7 & (1u << 8);
    f.avx512f = (ebx7 & (1u << 16)) && os_zmm;
    f.avx512dq = (ebx7 & (1u << 17)) && os_zmm;
    f.avx512cd = (ebx7 & (1u << 28)) && os_zmm;
    f.avx512bw = (ebx7 & (1u << 30)) && os_zmm;
    f.avx512vl = (ebx7 & (1u << 31)) && os_zmm;
    if (r[0] >= 1) {  // leaf 7's highest sub-leaf
      cpuid(7, 1, r);
      f.avx512bf16 = (r[0] & (1u << 5)) && os_zmm;
    }
  }
  cpuid(0x80000000u, 0, r);
  if (r[0] >= 0x80000001u) {
    cpuid(0x80000001u, 0, r);
    f.lahf = r[2] & (1u << 0);
    f.lzcnt = r[2] & (1u << 5);
  }
  return f;
}

// The x86-64 micro-architecture levels exactly as GCC's -march=x86-64-v2/v3/v4 define them.
bool level_v2(const CpuFeatures& f) {
  return f.sse3 && f.ssse3 && f.sse41 && f.sse42 && f.popcnt && f.cx16 && f.lahf;
}
bool level_v3(const CpuFeatures& f) {
  return level_v2(f) && f.avx && f.avx2 && f.fma && f.f16c && f.bmi1 && f.bmi2 && f.lzcnt && f.movbe;
}
bool level_v4(const CpuFeatures& f) {
  return level_v3(f) && f.avx512f && f.avx512bw && f.avx512cd && f.avx512dq && f.avx512vl;
}
#else
CpuFeatures detect() { return {}; }
#endif

const CpuFeatures& features() {
  static const CpuFeatures f = detect();
  return f;
}

// The sets this CPU can run, best first.
std::vector<const KernelTable*> runnable() {
  std::vector<const KernelTable*> out;
#ifdef PERM_X86_64
  const CpuFeatures& f = features();
  if (level_v4(f)) out.push_back(&x86_64_v4::table);
  if (level_v3(f)) out.push_back(&x86_64_v3::table);
  out.push_back(&x86_64_v2::table);  // the library itself needs x86-64-v2
#else
  out.push_back(&generic::table);
#endif
  return out;
}

const KernelTable* find_runnable(const std::string& isa) {
  std::string names;
  for (const KernelTable* t : runnable()) {
    if (isa == t->isa) return t;
    names += (names.empty() ? "" : ", ") + std::string(t->isa);
  }
  throw std::invalid_argument("kernel set '" + isa + "' is not one this CPU can run (it can run: " + names + ")");
}

const KernelTable* initial() {
  const char* env = std::getenv("PERM_ISA");
  if (!env || !*env) return runnable().front();
  try {
    return find_runnable(env);
  } catch (const std::invalid_argument& e) {
    throw std::invalid_argument(std::string("PERM_ISA: ") + e.what());
  }
}

std::atomic<const KernelTable*> g_table{nullptr};

}  // namespace

const Bf16KernelTable* bf16_kernels() {
#if defined(PERM_X86_64) && defined(PERM_HAVE_BF16_KERNELS)
  if (features().avx512bf16 && &kernels() == &x86_64_v4::table) return &x86_64_v4_bf16::bf16_table;
#endif
  return nullptr;
}

const KernelTable& kernels() {
  const KernelTable* t = g_table.load(std::memory_order_acquire);
  if (!t) {
    t = initial();  // throws on a bad PERM_ISA, naming what is possible
    g_table.store(t, std::memory_order_release);
  }
  return *t;
}

}  // namespace perm::cpu

namespace perm {

namespace {
// Read from the binary by addon/tools/package.py (which refuses to package a native-arch module).
#ifdef PERM_BUILD_NATIVE_ARCH
#define PERM_BUILD_ARCH_NAME "native"
#else
#define PERM_BUILD_ARCH_NAME "portable"
#endif
[[gnu::used]] const char kBuildMarker[] = "PERM_BUILD_ARCH=" PERM_BUILD_ARCH_NAME ";";
}  // namespace

SystemInfo system_info() {
  SystemInfo s;
  s.kernel_isa = cpu::kernels().isa;
  for (const cpu::KernelTable* t : cpu::runnable()) s.kernel_isas.push_back(t->isa);
  s.build_arch = PERM_BUILD_ARCH_NAME;
#if defined(__clang__)
  s.compiler = "Clang " __clang_version__;
#elif defined(__GNUC__)
  s.compiler = "GCC " __VERSION__;
#elif defined(_MSC_VER)
  s.compiler = "MSVC " + std::to_string(_MSC_VER);
#endif
  const cpu::CpuFeatures& f = cpu::features();
  s.cpu_vendor = f.vendor;
  const std::pair<const char*, bool> named[] = {
      {"sse4.2", f.sse42},       {"avx", f.avx},           {"avx2", f.avx2},         {"fma", f.fma},
      {"avx512f", f.avx512f},    {"avx512bw", f.avx512bw}, {"avx512cd", f.avx512cd}, {"avx512dq", f.avx512dq},
      {"avx512vl", f.avx512vl},  {"avx512bf16", f.avx512bf16}};
  for (const auto& [name, has] : named)
    if (has) s.cpu_features.push_back(name);
#ifdef _OPENMP
  s.max_threads = omp_get_max_threads();
#endif
  s.usable_cpus = usable_cpus();
  s.omp_spin_count = omp_spin_count();
  s.bf16 = cpu::bf16_kernels() != nullptr;
  return s;
}

void set_kernel_isa(const std::string& isa) {
  cpu::g_table.store(cpu::find_runnable(isa), std::memory_order_release);
}

std::string describe_system(const SystemInfo& s) {
  auto join = [](const std::vector<std::string>& v) {
    std::string o;
    for (const auto& x : v) o += (o.empty() ? "" : " ") + x;
    return o.empty() ? std::string("-") : o;
  };
  std::string o;
  o += "kernels: " + s.kernel_isa + " (this CPU can run: " + join(s.kernel_isas) + ")\n";
  o += "build: " + s.build_arch + ", " + s.compiler + ", perm " PERM_VERSION "\n";
  o += "cpu: " + (s.cpu_vendor.empty() ? std::string("-") : s.cpu_vendor) + ", " + join(s.cpu_features) + "\n";
  o += std::string("bfloat16 convolutions: ") + (s.bf16 ? "available" : "not on this CPU / kernel set") + "\n";
  o += "threads: " + std::to_string(s.max_threads) + " (usable CPUs: " + std::to_string(s.usable_cpus) + ")\n";
  o += "openmp waits: " +
       std::string(s.omp_spin_count == 0  ? "passive (spin count 0)"
                   : s.omp_spin_count < 0 ? "unknown"
                                          : "spin " + std::to_string(s.omp_spin_count) +
                                                " times before sleeping (set OMP_WAIT_POLICY=PASSIVE before start)") +
       "\n";
  return o;
}

}  // namespace perm
