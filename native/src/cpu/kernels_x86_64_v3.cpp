// The kernels built for x86-64-v3 (compiled with -march=x86-64-v3; see kernels_impl.inc).
#define PERM_KERNEL_NS x86_64_v3
#define PERM_KERNEL_ISA_NAME "x86-64-v3"
#include "kernels_impl.inc"
