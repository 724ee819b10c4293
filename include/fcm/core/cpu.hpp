// Which matrix-product kernel runs: chosen at run time from the CPU's features, whatever flags the program
// was compiled with, so that the portable build (no -march) runs the same AVX-512 or AVX2 code as a native one.
//
//   GemmKernel::eigen        Eigen's product as compiled (SSE2 in a portable x86-64 build): any CPU
//   GemmKernel::avx2         the packed-panel kernel on 256-bit FMA (AVX2 + FMA)
//   GemmKernel::avx512       the packed-panel kernel on 512-bit FMA (AVX-512F)
//   GemmKernel::avx512_bf16  weights and activations rounded to bfloat16, products summed in float by
//                            VDPBF16PS (AVX-512 BF16); opt-in (Precision::bf16), never chosen for fp32
//
// The environment variable FCM_ISA caps the choice for the whole process: FCM_ISA=avx2 runs the AVX2 kernel
// on an AVX-512 machine, FCM_ISA=scalar runs Eigen's product (for comparisons and for CPUs whose wide units
// are slow). It is read once, at the first kernel choice; an unknown value is an error naming it.
//
// The kernels are compiled in every translation unit with GCC/Clang function target attributes, so their
// code does not depend on the translation unit's flags (nn/packed_gemm.hpp says why that keeps the ODR).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"

#include <cstdlib>
#include <string>
#include <string_view>

namespace fcm::inline FCM_ABI {

enum class GemmKernel { eigen, avx2, avx512, avx512_bf16 };

// The arithmetic of the flow head's weight products on the sampling path (fp32: the reference).
enum class Precision { fp32, bf16 };

inline const char* kernel_name(GemmKernel k) {
  switch (k) {
    case GemmKernel::eigen: return "eigen";
    case GemmKernel::avx2: return "avx2";
    case GemmKernel::avx512: return "avx512";
    case GemmKernel::avx512_bf16: return "avx512_bf16";
  }
  return "?";
}

inline const char* precision_name(Precision p) { return p == Precision::bf16 ? "bf16" : "fp32"; }

inline Precision parse_precision(std::string_view s, std::string_view who) {
  if (s == "fp32") return Precision::fp32;
  if (s == "bf16") return Precision::bf16;
  throw ConfigError(std::string(who) + ": precision '" + std::string(s) + "' is not one of fp32, bf16");
}

// What this CPU (and its operating system, which must save the wide registers) can run.
struct CpuFeatures {
  bool avx2_fma = false;
  bool avx512 = false;       // AVX-512F
  bool avx512_bf16 = false;  // AVX-512F + AVX512_BF16
};

inline CpuFeatures detect_cpu_features() {
  CpuFeatures f;
#if defined(__x86_64__) && defined(__GNUC__)
  // __builtin_cpu_supports also checks that the OS enabled the register state (XCR0).
  __builtin_cpu_init();
  f.avx2_fma = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  f.avx512 = __builtin_cpu_supports("avx512f");
  f.avx512_bf16 = f.avx512 && __builtin_cpu_supports("avx512bf16");
#endif
  return f;
}

// The highest kernel family FCM_ISA allows: "scalar" (Eigen only), "avx2", "avx512" or unset / empty (no cap).
enum class IsaCap { scalar, avx2, avx512 };

inline IsaCap parse_isa_cap(const char* value) {
  const std::string_view v = value ? value : "";
  if (v.empty() || v == "avx512") return IsaCap::avx512;
  if (v == "avx2") return IsaCap::avx2;
  if (v == "scalar") return IsaCap::scalar;
  throw ConfigError("environment variable FCM_ISA = '" + std::string(v) +
                    "': expected one of scalar, avx2, avx512 (or unset for the best this CPU has)");
}

// The kernel for `precision` given the CPU and the cap: the fastest fp32 kernel the CPU has for fp32; for
// bf16 the bf16 kernel, or a ConfigError saying what is missing (bf16 is asked for, never fallen back from).
inline GemmKernel choose_gemm_kernel(Precision precision, const CpuFeatures& cpu, IsaCap cap) {
  if (precision == Precision::bf16) {
    if (cap != IsaCap::avx512)
      throw ConfigError("precision bf16 needs the AVX-512 BF16 kernel, but FCM_ISA caps the kernels at " +
                        std::string(cap == IsaCap::avx2 ? "avx2" : "scalar"));
    if (!cpu.avx512_bf16)
      throw ConfigError("precision bf16 needs a CPU with AVX-512 BF16 (VDPBF16PS); this one has not: use fp32");
    return GemmKernel::avx512_bf16;
  }
  if (cap == IsaCap::avx512 && cpu.avx512) return GemmKernel::avx512;
  if (cap != IsaCap::scalar && cpu.avx2_fma) return GemmKernel::avx2;
  return GemmKernel::eigen;
}

// This process's choice: the CPU is probed and FCM_ISA read once (thread-safe static initialisation).
inline GemmKernel gemm_kernel(Precision precision = Precision::fp32) {
  static const CpuFeatures cpu = detect_cpu_features();
  static const IsaCap cap = parse_isa_cap(std::getenv("FCM_ISA"));
  return choose_gemm_kernel(precision, cpu, cap);
}

// Whether `k` can run on this CPU (tests run every kernel the machine has, whatever FCM_ISA says).
inline bool kernel_supported(GemmKernel k) {
  static const CpuFeatures cpu = detect_cpu_features();
  switch (k) {
    case GemmKernel::eigen: return true;
    case GemmKernel::avx2: return cpu.avx2_fma;
    case GemmKernel::avx512: return cpu.avx512;
    case GemmKernel::avx512_bf16: return cpu.avx512_bf16;
  }
  return false;
}

}  // namespace fcm::inline FCM_ABI
