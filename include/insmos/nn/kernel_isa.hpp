// Run-time choice of the instruction set of the hand-written kernels (sparse_conv, dense_conv).
//
// The kernels are compiled for generic x86-64 (or whatever the build targets), AVX2+FMA and
// AVX-512VL, and the best one the CPU supports is used, so a build without -march=native still
// runs vector code. Results can differ in the last bits between ISAs (FMA vs mul+add); within
// one ISA they are deterministic and independent of the thread count.
#pragma once

namespace insmos {

enum class KernelIsa { kGeneric = 0, kAvx2 = 1, kAvx512 = 2 };

/// The best ISA of this CPU.
KernelIsa best_kernel_isa();
/// The ISA in use (best_kernel_isa() unless overridden).
KernelIsa kernel_isa();
/// Forces an ISA (for benchmarks and tests); false (no change) when the CPU lacks it.
bool set_kernel_isa(KernelIsa isa);
void reset_kernel_isa();
const char* kernel_isa_name(KernelIsa isa);

}  // namespace insmos
