find_package(benchmark REQUIRED)

# Benchmarks are always optimised, whatever the build type of the rest, so figures stay comparable.
add_executable(fcm_bench bench_layers.cpp)
target_link_libraries(fcm_bench PRIVATE fcm::fcm fcm_build_flags benchmark::benchmark_main)
target_compile_options(fcm_bench PRIVATE -O3)
target_compile_definitions(fcm_bench PRIVATE NDEBUG)
