find_package(Catch2 2.13 REQUIRED)
include(Catch)

# One test executable from a handful of translation units (each about one area), linked against Catch2's
# prebuilt main: two cores build it, and adding a test file does not add a link step.
file(GLOB FCM_TEST_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/*_test.cpp)
# FCM_TEST_ONLY="model;flow_perf_path": build only those test files (the ThreadSanitizer preset's subset).
set(FCM_TEST_ONLY "" CACHE STRING "Build only these *_test.cpp files (names without _test.cpp); empty: all")
if(FCM_TEST_ONLY)
  set(FCM_TEST_SOURCES "")
  foreach(name IN LISTS FCM_TEST_ONLY)
    list(APPEND FCM_TEST_SOURCES ${CMAKE_CURRENT_SOURCE_DIR}/${name}_test.cpp)
  endforeach()
endif()
add_executable(fcm_tests ${FCM_TEST_SOURCES} odr_second_tu.cpp support/allocation_counter.cpp)
target_link_libraries(fcm_tests PRIVATE fcm::fcm fcm_build_flags Catch2::Catch2WithMain)
# The tests are small and compile-bound: at -O1 each translation unit builds in about half the time of -O3,
# and the suite still runs in seconds. Set FCM_TEST_OPT_FLAGS to "" to test at the build type's level.
set(FCM_TEST_OPT_FLAGS "-O1" CACHE STRING "Optimisation flags appended for the test executable")
separate_arguments(fcm_test_opt UNIX_COMMAND "${FCM_TEST_OPT_FLAGS}")
target_compile_options(fcm_tests PRIVATE ${fcm_test_opt})
# Real data and golden outputs live outside the project (../shared when run here and in CI); the environment
# variables FCM_DATA_DIR / FCM_GOLDEN_DIR override these at run time (tests/support/paths.hpp).
set(FCM_DATA_DIR "${PROJECT_SOURCE_DIR}/../shared/data" CACHE PATH "Motion data for the tests")
set(FCM_GOLDEN_DIR "${PROJECT_SOURCE_DIR}/../shared/golden" CACHE PATH "Golden reference outputs for the tests")
target_compile_definitions(fcm_tests PRIVATE
  FCM_TEST_FIXTURES_DIR="${CMAKE_CURRENT_SOURCE_DIR}/parity/fixtures"
  FCM_TEST_DATA_DIR="${FCM_DATA_DIR}"
  FCM_TEST_GOLDEN_DIR="${FCM_GOLDEN_DIR}")
# A Catch2 case that cannot run here (Blender missing) says SKIPPED and ctest reports it as skipped; a name
# that matches no test case ("No tests ran", which Catch2 exits 0 on) fails instead of passing silently.
catch_discover_tests(fcm_tests PROPERTIES SKIP_REGULAR_EXPRESSION "SKIPPED: " FAIL_REGULAR_EXPRESSION "No tests ran")

# The fuzz targets' kept corpora (seeds and every crash reproducer found, tests/fuzz/corpus/<target>), replayed
# through the same target functions libFuzzer runs, in this build's compiler and flags (docs/reliability.md).
include(${CMAKE_CURRENT_SOURCE_DIR}/fuzz/targets.cmake)
add_executable(fcm_fuzz_replay fuzz/replay_main.cpp fuzz/targets.cpp)
target_link_libraries(fcm_fuzz_replay PRIVATE fcm::fcm fcm_build_flags)
target_compile_options(fcm_fuzz_replay PRIVATE ${fcm_test_opt})
foreach(t IN LISTS FCM_FUZZ_TARGETS)
  add_test(NAME fuzz_replay_${t} COMMAND fcm_fuzz_replay ${t} ${CMAKE_CURRENT_SOURCE_DIR}/fuzz/corpus/${t})
endforeach()

# Packaging: install into a scratch prefix, then build a separate project that uses find_package(fcm).
add_test(NAME package_consumer
  COMMAND ${CMAKE_COMMAND}
    -DFCM_SOURCE_DIR=${PROJECT_SOURCE_DIR}
    -DWORK_DIR=${CMAKE_CURRENT_BINARY_DIR}/consumer-work
    -DGENERATOR=${CMAKE_GENERATOR}
    -DCXX_COMPILER=${CMAKE_CXX_COMPILER}
    -P ${CMAKE_CURRENT_SOURCE_DIR}/consumer/run_consumer_test.cmake)

# Compile-failure tests (Eigen's failtest idea): each file must compile as is, and must fail to compile
# with -DFCM_SHOULD_FAIL with exactly one error, the library's own message (the regular expression).
function(fcm_add_failtest name message)
  set(src ${CMAKE_CURRENT_SOURCE_DIR}/failtest/${name}.cpp)
  get_target_property(eigen_inc Eigen3::Eigen INTERFACE_INCLUDE_DIRECTORIES)
  set(cmd ${CMAKE_CXX_COMPILER} -std=c++20 -fsyntax-only -I${PROJECT_SOURCE_DIR}/include -I${eigen_inc} ${src})
  add_test(NAME failtest_${name}_ok COMMAND ${cmd})
  string(REPLACE ";" "|" cmd_arg "${cmd};-DFCM_SHOULD_FAIL")  # one argument; the script splits it again
  add_test(NAME failtest_${name}_ko
    COMMAND ${CMAKE_COMMAND} "-DCMD=${cmd_arg}" "-DMESSAGE=${message}"
      -P ${CMAKE_CURRENT_SOURCE_DIR}/failtest/expect_one_error.cmake)
endfunction()
fcm_add_failtest(not_a_module "this type is not a module: it must provide")

# The committed parity fixtures must be exactly what the generators produce today.
find_program(FCM_SYSTEM_PYTHON NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
if(FCM_SYSTEM_PYTHON)
  add_test(NAME parity_fixtures_fresh COMMAND ${FCM_SYSTEM_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/parity/check_fresh.py)
  # docs/map.md cites files and symbols with line anchors: all must exist and point at the definitions.
  add_test(NAME docs_map_anchors COMMAND ${FCM_SYSTEM_PYTHON} ${PROJECT_SOURCE_DIR}/scripts/check-map.py)
  # The ABI namespace and no leaking macros, in every header.
  add_test(NAME header_rules COMMAND ${FCM_SYSTEM_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/structure/check_headers.py)
  # The T2M evaluator at its published size: a random finest.tar converted and loaded in C++ (87 MB, made here).
  add_test(NAME parity_t2m_full_size
    COMMAND ${FCM_SYSTEM_PYTHON} ${CMAKE_CURRENT_SOURCE_DIR}/parity/run_t2m_full_size.py $<TARGET_FILE:fcm_tests>)
endif()

# catch_discover_tests passes each name to the executable as a test spec: '[' starts a tag and ';' splits
# CMake's list, so such a name silently runs nothing ("No tests ran", exit 0). Keep names free of them.
add_test(NAME catch_test_names_are_safe
  COMMAND sh -c "! '$<TARGET_FILE:fcm_tests>' --list-test-names-only | grep -n '[][;]'")
fcm_add_failtest(bad_quantizer "fcm::Hybrid: the Quantizer slot needs backward.ctx, dz_q, commit_weight.")
# One per slot contract: each names the first missing member in one sentence (and prints no other error).
fcm_add_failtest(bad_solver "the Solver needs `static constexpr const char\\* name`")
fcm_add_failtest(bad_flow_block "fcm::FlowBlock: the block needs the sampling path")
fcm_add_failtest(bad_generator "fcm::Generator: the generator needs")
fcm_add_failtest(unnamed_component "fcm::run::component_name<X> has no `value` for this type")
fcm_add_failtest(bad_text_encoder "fcm::TextEncoder: the encoder must provide `Index dim\\(\\) const`")

# Two translation units built with different flags (one with OpenMP, one without) in one program: each gets
# its own fcm symbols through the ABI namespace (include/fcm/core/abi.hpp). Not linked to fcm_build_flags,
# whose native preset would put OpenMP on both.
find_package(OpenMP COMPONENTS CXX)
if(OpenMP_CXX_FOUND)
  add_executable(fcm_abi_mix abi/mix_main.cpp abi/mix_other.cpp)
  target_link_libraries(fcm_abi_mix PRIVATE fcm::fcm ${OpenMP_CXX_LIBRARIES})
  target_compile_options(fcm_abi_mix PRIVATE -Wall -Wextra -Wpedantic)
  set_source_files_properties(abi/mix_other.cpp PROPERTIES COMPILE_OPTIONS "${OpenMP_CXX_FLAGS}")
  target_link_options(fcm_abi_mix PRIVATE ${OpenMP_CXX_FLAGS})
  add_test(NAME abi_mixed_flags COMMAND fcm_abi_mix)
endif()
