# A downstream project, as a user writes it: either the installed package (default) or the source tree
# vendored with add_subdirectory (-DFCM_SOURCE_DIR=...). Both must give the same target fcm::fcm.
cmake_minimum_required(VERSION 3.21)
project(fcm_consumer LANGUAGES CXX)
if(FCM_SOURCE_DIR)
  add_subdirectory(${FCM_SOURCE_DIR} fcm)
  if(FCM_BUILD_TESTS OR FCM_BUILD_BENCHMARKS)
    message(FATAL_ERROR "fcm's tests and benchmarks must default to OFF when it is not the top-level project")
  endif()
else()
  find_package(fcm 0.1 CONFIG REQUIRED)
endif()
add_executable(consumer main.cpp)
target_link_libraries(consumer PRIVATE fcm::fcm)

# The optional MPI component, when the installation (or the vendored tree) has it: a data-parallel program.
if(NOT FCM_SOURCE_DIR)
  find_package(fcm 0.1 CONFIG OPTIONAL_COMPONENTS mpi)
endif()
if(TARGET fcm::mpi)
  add_executable(consumer_mpi main_mpi.cpp)
  target_link_libraries(consumer_mpi PRIVATE fcm::mpi)
endif()
