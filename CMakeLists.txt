cmake_minimum_required(VERSION 3.21)  # PROJECT_IS_TOP_LEVEL
project(fcm VERSION 0.1.0 DESCRIPTION "FlowCoMotion: text-to-motion with token-latent flow matching" LANGUAGES CXX)

include(GNUInstallDirs)
include(CMakePackageConfigHelpers)

option(FCM_BUILD_TESTS "Build the test suite" ${PROJECT_IS_TOP_LEVEL})
option(FCM_BUILD_BENCHMARKS "Build the Google Benchmark micro-benchmarks" ${PROJECT_IS_TOP_LEVEL})
option(FCM_BUILD_EXAMPLES "Build the examples and the flowcomotion tool" ${PROJECT_IS_TOP_LEVEL})
option(FCM_NATIVE "Optimise for this machine (-O3 -march=native) and use OpenMP" OFF)
option(FCM_SANITIZE "Build with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)
option(FCM_SANITIZE_THREAD "Build with ThreadSanitizer (the threaded tests: the `tsan` preset)" OFF)
option(FCM_FUZZ "Build the libFuzzer harnesses of tests/fuzz (clang)" OFF)
option(FCM_TOOL_GENERATE_ONLY "Build flowcomotion with generate, convert and view only (scripts/demo.sh)" OFF)
option(FCM_WITH_MPI "Build the optional fcm::mpi component (data-parallel training) when MPI is found" ON)

if(PROJECT_IS_TOP_LEVEL AND NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(xtl REQUIRED)
find_package(xtensor REQUIRED)
find_package(nlohmann_json 3 REQUIRED)
find_package(range-v3 REQUIRED)

# The library: headers only, so an INTERFACE target carrying include paths, C++20 and dependencies.
add_library(fcm INTERFACE)
add_library(fcm::fcm ALIAS fcm)
target_include_directories(fcm INTERFACE
  $<BUILD_INTERFACE:${PROJECT_SOURCE_DIR}/include>
  $<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>)
target_compile_features(fcm INTERFACE cxx_std_20)
target_link_libraries(fcm INTERFACE Eigen3::Eigen xtensor nlohmann_json::nlohmann_json range-v3::range-v3)

# The optional MPI component: fcm/train/mpi.hpp's communicator for `mpirun -np N flowcomotion train`
# (docs/distributed.md). The header-only core never needs it; off, or absent MPI, leaves everything else as is.
set(FCM_HAVE_MPI OFF)
if(FCM_WITH_MPI)
  find_package(MPI COMPONENTS CXX QUIET)
  if(MPI_CXX_FOUND)
    set(FCM_HAVE_MPI ON)
    add_library(fcm_mpi INTERFACE)
    add_library(fcm::mpi ALIAS fcm_mpi)
    set_target_properties(fcm_mpi PROPERTIES EXPORT_NAME mpi)
    target_link_libraries(fcm_mpi INTERFACE fcm MPI::MPI_CXX)
    target_compile_definitions(fcm_mpi INTERFACE FCM_WITH_MPI=1)
    message(STATUS "fcm: MPI ${MPI_CXX_VERSION} found: building the fcm::mpi component")
  else()
    message(STATUS "fcm: MPI not found: no fcm::mpi component (data-parallel training needs libopenmpi-dev)")
  endif()
endif()

# Flags for this project's own binaries (never pushed onto consumers: arch flags are the consumer's choice,
# and mixing them across translation units breaks the ODR of inline SIMD code).
add_library(fcm_build_flags INTERFACE)
target_compile_options(fcm_build_flags INTERFACE -Wall -Wextra -Wpedantic)
if(FCM_NATIVE)
  find_package(OpenMP REQUIRED COMPONENTS CXX)
  target_compile_options(fcm_build_flags INTERFACE -O3 -march=native)
  target_link_libraries(fcm_build_flags INTERFACE OpenMP::OpenMP_CXX)
endif()
if(FCM_SANITIZE)
  target_compile_options(fcm_build_flags INTERFACE -fsanitize=address,undefined -fno-omit-frame-pointer
                                                   -fno-sanitize-recover=undefined)
  target_link_options(fcm_build_flags INTERFACE -fsanitize=address,undefined)
endif()
if(FCM_SANITIZE_THREAD)
  if(FCM_SANITIZE OR FCM_NATIVE)
    message(FATAL_ERROR "FCM_SANITIZE_THREAD excludes FCM_SANITIZE (ASan) and FCM_NATIVE (OpenMP's runtime is not instrumented)")
  endif()
  target_compile_options(fcm_build_flags INTERFACE -fsanitize=thread -fno-omit-frame-pointer)
  target_link_options(fcm_build_flags INTERFACE -fsanitize=thread)
endif()

if(FCM_BUILD_TESTS)
  enable_testing()
  add_subdirectory(tests)
endif()
if(FCM_FUZZ)
  add_subdirectory(tests/fuzz)
endif()
if(FCM_BUILD_BENCHMARKS)
  add_subdirectory(bench)
endif()
if(FCM_BUILD_EXAMPLES AND EXISTS ${PROJECT_SOURCE_DIR}/examples/CMakeLists.txt)
  add_subdirectory(examples)
endif()

# Installation and the exported package: find_package(fcm CONFIG REQUIRED) + fcm::fcm.
install(TARGETS fcm EXPORT fcmTargets)
if(FCM_HAVE_MPI)
  install(TARGETS fcm_mpi EXPORT fcmMpiTargets)
  install(EXPORT fcmMpiTargets NAMESPACE fcm:: DESTINATION ${CMAKE_INSTALL_DATADIR}/cmake/fcm)
endif()
install(DIRECTORY include/fcm DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
set(FCM_CMAKE_DIR ${CMAKE_INSTALL_DATADIR}/cmake/fcm)
install(EXPORT fcmTargets NAMESPACE fcm:: DESTINATION ${FCM_CMAKE_DIR})
configure_package_config_file(cmake/fcmConfig.cmake.in ${PROJECT_BINARY_DIR}/fcmConfig.cmake
  INSTALL_DESTINATION ${FCM_CMAKE_DIR} NO_SET_AND_CHECK_MACRO)
write_basic_package_version_file(${PROJECT_BINARY_DIR}/fcmConfigVersion.cmake
  COMPATIBILITY SameMinorVersion ARCH_INDEPENDENT)
install(FILES ${PROJECT_BINARY_DIR}/fcmConfig.cmake ${PROJECT_BINARY_DIR}/fcmConfigVersion.cmake
  DESTINATION ${FCM_CMAKE_DIR})
