// The kernels built with the compiler's default flags: the only set on CPUs other than x86-64.
#define PERM_KERNEL_NS generic
#define PERM_KERNEL_ISA_NAME "generic"
#include "kernels_impl.inc"
