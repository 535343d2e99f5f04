// Private: PERM_TARGET_CLONES before a function compiles it for the baseline, x86-64-v3 (AVX2+FMA) and
// x86-64-v4 (AVX-512), and the loader picks the best the CPU runs (GCC function multi-versioning, an ifunc).
// For plain loops that vectorise (no Eigen: Eigen picks its packets from the translation unit's flags, so its
// kernels go through cpu/kernels.h instead). Nothing on other compilers, CPUs or a -march=native build.
#pragma once

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__) && \
    !defined(PERM_BUILD_NATIVE_ARCH)
#define PERM_TARGET_CLONES __attribute__((target_clones("default", "arch=x86-64-v3", "arch=x86-64-v4")))
#else
#define PERM_TARGET_CLONES
#endif
