// The library's version, and the ABI namespace: every fcm entity lives in an inline namespace whose name spells the build options that
// change what the headers compile to, e.g. fcm::abi_v0_1_generic_pool::Linear<float>.
//
// fcm is header-only, and its inline code compiles differently by flag: every Eigen expression inside it is
// vectorised for the translation unit's -m flags (AVX-512 under __AVX512F__), and ForkJoin is an OpenMP team
// under _OPENMP and a thread pool without it. Two translation units of one program built with different flags
// would otherwise both emit, say, fcm::LayerNorm<float>::forward() under one mangled name with two different
// bodies, and the linker would keep one of them for both: an ODR violation that links silently and may run
// AVX-512 instructions in the part built for a plain x86-64. (The packed matrix kernels are the exception:
// they carry their own target attributes and are chosen at run time, so they are the same code under any
// flags: core/packed_gemm.hpp.)
// With the flags in the namespace, each translation unit gets its own symbols (two copies of the code, both
// correct); a type passed between two such units fails to link instead of misbehaving. Source code is not
// affected: `fcm::Linear<float>` names the inline namespace's class, and a user's specialisation of an fcm
// trait written as `template <> struct fcm::X<Mine>` specialises it too.
#pragma once

#define FCM_VERSION_MAJOR 0
#define FCM_VERSION_MINOR 1
#define FCM_VERSION_PATCH 0

#if defined(__AVX512F__)
#define FCM_DETAIL_ABI_ISA avx512
#else
#define FCM_DETAIL_ABI_ISA generic
#endif

#if defined(_OPENMP)
#define FCM_DETAIL_ABI_THREADS omp
#else
#define FCM_DETAIL_ABI_THREADS pool
#endif

#define FCM_DETAIL_ABI_JOIN_(major, minor, isa, threads) abi_v##major##_##minor##_##isa##_##threads
#define FCM_DETAIL_ABI_JOIN(major, minor, isa, threads) FCM_DETAIL_ABI_JOIN_(major, minor, isa, threads)

// The name of the inline namespace, e.g. abi_v0_1_avx512_omp. The version is the library's major.minor: a
// release that changes a layout gets a new one. Headers open it as `namespace fcm::inline FCM_ABI {`.
#define FCM_ABI FCM_DETAIL_ABI_JOIN(FCM_VERSION_MAJOR, FCM_VERSION_MINOR, FCM_DETAIL_ABI_ISA, FCM_DETAIL_ABI_THREADS)

#define FCM_DETAIL_ABI_STRING_(x) #x
#define FCM_DETAIL_ABI_STRING(x) FCM_DETAIL_ABI_STRING_(x)

namespace fcm::inline FCM_ABI {

// The ABI namespace's name as a string, e.g. "abi_v0_1_generic_pool": what this translation unit was built as.
inline constexpr const char* abi_name = FCM_DETAIL_ABI_STRING(FCM_ABI);

}  // namespace fcm::inline FCM_ABI
