find_package(benchmark REQUIRED)

# Benchmarks are always optimised, whatever the build type of the rest, so figures stay comparable.
function(fcm_add_benchmark target source)
  add_executable(${target} ${source})
  target_link_libraries(${target} PRIVATE fcm::fcm fcm_build_flags benchmark::benchmark_main)
  target_compile_options(${target} PRIVATE -O3)
  target_compile_definitions(${target} PRIVATE NDEBUG)
endfunction()

fcm_add_benchmark(fcm_bench bench_layers.cpp)       # every layer at the paper's shapes + the GEMM baseline
fcm_add_benchmark(fcm_bench_repr bench_repr.cpp)    # encoder / decoder forward and backward
fcm_add_benchmark(fcm_bench_flow bench_flow.cpp)    # flow head: one velocity evaluation, a 40-step CFG sample
fcm_add_benchmark(fcm_bench_train bench_train.cpp)  # training steps: the flow head at batch 64
fcm_add_benchmark(fcm_bench_motion bench_motion.cpp)  # retargeting, rig maps, BVH and glTF writing (real clips)
set(FCM_BENCH_DATA_DIR "${PROJECT_SOURCE_DIR}/../shared/data" CACHE PATH "Motion data for the motion benchmarks (FCM_DATA_DIR overrides)")
target_compile_definitions(fcm_bench_motion PRIVATE FCM_BENCH_DATA_DIR="${FCM_BENCH_DATA_DIR}")
if(FCM_HAVE_MPI)  # the collectives of data-parallel training between mpirun's ranks (docs/distributed.md)
  add_executable(fcm_bench_mpi bench_mpi.cpp)
  target_link_libraries(fcm_bench_mpi PRIVATE fcm::fcm fcm::mpi fcm_build_flags benchmark::benchmark)
  target_compile_options(fcm_bench_mpi PRIVATE -O3)
  target_compile_definitions(fcm_bench_mpi PRIVATE NDEBUG)
endif()
