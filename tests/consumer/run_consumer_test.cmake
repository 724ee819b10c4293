# Installs fcm into WORK_DIR/prefix and builds tests/consumer as an independent project against it, then
# builds the same project with fcm pulled in by add_subdirectory.
file(REMOVE_RECURSE ${WORK_DIR})
set(prefix ${WORK_DIR}/prefix)
foreach(step
    "configure-fcm;${CMAKE_COMMAND};-S;${FCM_SOURCE_DIR};-B;${WORK_DIR}/fcm-build;-G;${GENERATOR};-DCMAKE_INSTALL_PREFIX=${prefix};-DFCM_BUILD_TESTS=OFF;-DFCM_BUILD_BENCHMARKS=OFF;-DFCM_BUILD_EXAMPLES=OFF"
    "install-fcm;${CMAKE_COMMAND};--install;${WORK_DIR}/fcm-build"
    "configure-consumer;${CMAKE_COMMAND};-S;${FCM_SOURCE_DIR}/tests/consumer;-B;${WORK_DIR}/consumer-build;-G;${GENERATOR};-DCMAKE_PREFIX_PATH=${prefix};-DCMAKE_CXX_COMPILER=${CXX_COMPILER}"
    "build-consumer;${CMAKE_COMMAND};--build;${WORK_DIR}/consumer-build"
    "run-consumer;${WORK_DIR}/consumer-build/consumer"
    "configure-subdirectory;${CMAKE_COMMAND};-S;${FCM_SOURCE_DIR}/tests/consumer;-B;${WORK_DIR}/subdir-build;-G;${GENERATOR};-DFCM_SOURCE_DIR=${FCM_SOURCE_DIR};-DCMAKE_CXX_COMPILER=${CXX_COMPILER}"
    "build-subdirectory;${CMAKE_COMMAND};--build;${WORK_DIR}/subdir-build"
    "run-subdirectory;${WORK_DIR}/subdir-build/consumer")
  list(POP_FRONT step name)
  execute_process(COMMAND ${step} RESULT_VARIABLE rc OUTPUT_VARIABLE out ERROR_VARIABLE err)
  if(NOT rc EQUAL 0)
    message(FATAL_ERROR "consumer test: step '${name}' failed (${rc})\n${out}\n${err}")
  endif()
  message(STATUS "${name}: ok ${out}")
endforeach()
