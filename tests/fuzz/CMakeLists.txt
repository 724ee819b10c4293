# libFuzzer harnesses (clang only; the `fuzz` preset): fcm_fuzz_<target> for every target of targets.hpp,
# built with AddressSanitizer and UndefinedBehaviorSanitizer. scripts/fuzz.sh builds the seed corpora from
# real files and runs them. The replay of the kept corpora is part of the ordinary test suite (tests/CMakeLists.txt).
if(NOT CMAKE_CXX_COMPILER_ID MATCHES "Clang")
  message(FATAL_ERROR "FCM_FUZZ needs clang (libFuzzer): configure with the `fuzz` preset or -DCMAKE_CXX_COMPILER=clang++")
endif()
include(${CMAKE_CURRENT_SOURCE_DIR}/targets.cmake)
set(fcm_fuzz_sanitizers -fsanitize=address,undefined -fno-sanitize-recover=undefined -fno-omit-frame-pointer)
add_library(fcm_fuzz_targets OBJECT targets.cpp)
target_link_libraries(fcm_fuzz_targets PUBLIC fcm::fcm)
target_compile_options(fcm_fuzz_targets PUBLIC -g -O1 ${fcm_fuzz_sanitizers} -fsanitize=fuzzer-no-link)
foreach(t IN LISTS FCM_FUZZ_TARGETS)
  add_executable(fcm_fuzz_${t} libfuzzer_main.cpp)
  target_compile_definitions(fcm_fuzz_${t} PRIVATE FCM_FUZZ_TARGET=${t})
  target_link_libraries(fcm_fuzz_${t} PRIVATE fcm_fuzz_targets)
  target_link_options(fcm_fuzz_${t} PRIVATE ${fcm_fuzz_sanitizers} -fsanitize=fuzzer)
endforeach()
