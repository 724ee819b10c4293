# The flowcomotion command-line tool (convert, view, train, reconstruct, evaluate, generate, check-prompts,
# prepare-dataset, train-evaluator, evaluate-generation, variants),
# the two library examples, and their end-to-end tests.
find_package(CLI11 2.1 REQUIRED CONFIG)

# One source file per command (cli/main.cpp lists them); what they share is in cli/common.{hpp,cpp}; the 40
# model types generate, check-prompts and evaluate-generation load in cli/load_model.cpp.
set(fcm_tool_first_motion cli/main.cpp cli/common.cpp cli/convert.cpp cli/view.cpp cli/generate.cpp cli/load_model.cpp
  cli/rig.cpp cli/retarget.cpp)
set(fcm_tool_other_commands cli/train.cpp cli/reconstruct.cpp cli/evaluate.cpp cli/check_prompts.cpp
  cli/prepare_dataset.cpp cli/evaluation.cpp cli/variant_configs.cpp)
# Compiled as two unity translation units, one per core: each command file alone re-parses CLI11, Eigen and
# most of fcm, which made ten separate files cost ~4x the compile time of one. The files stay separate to read.
# The groups balance the measured compile times (docs/benchmarks.md, "Time to the first motion").
if(FCM_TOOL_GENERATE_ONLY)
  if(FCM_BUILD_TESTS)
    message(FATAL_ERROR "FCM_TOOL_GENERATE_ONLY=ON builds flowcomotion without the commands the tests run: "
                        "configure with -DFCM_TOOL_GENERATE_ONLY=OFF (the default preset does) or -DFCM_BUILD_TESTS=OFF")
  endif()
  add_executable(flowcomotion ${fcm_tool_first_motion})
  target_compile_definitions(flowcomotion PRIVATE FCM_TOOL_GENERATE_ONLY)
  # ~30 s of commands beside ~75 s of model types (one core each, -O3).
  set_source_files_properties(cli/main.cpp cli/common.cpp cli/convert.cpp cli/view.cpp cli/generate.cpp
    cli/rig.cpp cli/retarget.cpp PROPERTIES UNITY_GROUP tool_a)
  set_source_files_properties(cli/load_model.cpp PROPERTIES UNITY_GROUP tool_b)
else()
  add_executable(flowcomotion ${fcm_tool_first_motion} ${fcm_tool_other_commands})
  set_source_files_properties(cli/main.cpp cli/common.cpp cli/convert.cpp cli/view.cpp cli/train.cpp
    cli/evaluation.cpp cli/rig.cpp cli/retarget.cpp PROPERTIES UNITY_GROUP tool_a)
  set_source_files_properties(cli/reconstruct.cpp cli/evaluate.cpp cli/generate.cpp cli/load_model.cpp
    cli/check_prompts.cpp cli/prepare_dataset.cpp cli/variant_configs.cpp PROPERTIES UNITY_GROUP tool_b)
endif()
target_link_libraries(flowcomotion PRIVATE fcm::fcm fcm_build_flags CLI11::CLI11)
if(FCM_HAVE_MPI AND NOT FCM_TOOL_GENERATE_ONLY)
  target_link_libraries(flowcomotion PRIVATE fcm::mpi)  # train under mpirun (docs/distributed.md)
endif()
set_target_properties(flowcomotion PROPERTIES UNITY_BUILD ON UNITY_BUILD_MODE GROUP)
target_compile_definitions(flowcomotion PRIVATE FCM_TOOL_VERSION="${PROJECT_VERSION}"
  FCM_DEFAULT_MODEL_DIR="${PROJECT_SOURCE_DIR}/models/flowcomotion-small")
install(TARGETS flowcomotion RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})

# minimal_generate: a motion from text in ~20 lines; variants: one prompt through several compile-time models;
# custom_component: a coupling and a solver of one's own, trained and sampled through the open slots.
foreach(example minimal_generate variants custom_component)
  add_executable(${example} ${example}.cpp)
  target_link_libraries(${example} PRIVATE fcm::fcm fcm_build_flags)
endforeach()

if(FCM_BUILD_TESTS)
  # The same defaults as the C++ tests (tests/CMakeLists.txt); FCM_DATA_DIR / FCM_GOLDEN_DIR in the
  # environment override them when the tests run.
  set(FCM_DATA_DIR "${PROJECT_SOURCE_DIR}/../shared/data" CACHE PATH "Motion data for the tests")
  set(FCM_GOLDEN_DIR "${PROJECT_SOURCE_DIR}/../shared/golden" CACHE PATH "Golden reference outputs for the tests")
  find_program(FCM_SYSTEM_PYTHON NAMES python3 PATHS /usr/bin NO_DEFAULT_PATH)
  if(NOT FCM_SYSTEM_PYTHON)
    message(FATAL_ERROR "the flowcomotion tests need Debian's /usr/bin/python3 with numpy (scripts/setup.sh)")
  endif()
  # Good and bad paths of `flowcomotion convert` / `view`, against real BVH and the golden HumanML3D data.
  add_test(NAME cli_flowcomotion
    COMMAND ${FCM_SYSTEM_PYTHON} ${PROJECT_SOURCE_DIR}/tests/cli/run_cli_tests.py
      --binary $<TARGET_FILE:flowcomotion> --data-dir ${FCM_DATA_DIR} --golden-dir ${FCM_GOLDEN_DIR})
  # The HTML viewer rendered by headless Chromium: the figure must actually be drawn where it projects.
  add_test(NAME viewer_screenshot
    COMMAND ${FCM_SYSTEM_PYTHON} ${PROJECT_SOURCE_DIR}/tests/viewer/run_viewer_test.py
      --binary $<TARGET_FILE:flowcomotion> --golden-dir ${FCM_GOLDEN_DIR})
  set_tests_properties(cli_flowcomotion viewer_screenshot PROPERTIES TIMEOUT 300)
endif()

if(FCM_BUILD_TESTS)
  # train (stages 1 and 2, resume refusal) and reconstruct end to end on real Bandai clips, tiny model.
  add_test(NAME cli_train_reconstruct
    COMMAND ${FCM_SYSTEM_PYTHON} ${PROJECT_SOURCE_DIR}/tests/cli/train_smoke.py
      --binary $<TARGET_FILE:flowcomotion> --data-dir ${FCM_DATA_DIR})
  # generate / check-prompts end to end (a tiny run trained by the tool itself), outputs and error paths.
  add_test(NAME cli_generate
    COMMAND ${FCM_SYSTEM_PYTHON} ${PROJECT_SOURCE_DIR}/tests/cli/generate_test.py
      --binary $<TARGET_FILE:flowcomotion> --data-dir ${FCM_DATA_DIR})
  set_tests_properties(cli_train_reconstruct cli_generate PROPERTIES TIMEOUT 300)
  # prepare-dataset (generic preset) on a few real clips, training stage 1 on its output, and the error paths.
  add_test(NAME cli_prepare_dataset
    COMMAND ${FCM_SYSTEM_PYTHON} ${PROJECT_SOURCE_DIR}/tests/cli/test_prepare_dataset.py
      --binary $<TARGET_FILE:flowcomotion> --data-dir ${FCM_DATA_DIR})
  set_tests_properties(cli_prepare_dataset PROPERTIES TIMEOUT 300)
  # train-evaluator and evaluate-generation end to end (a tiny evaluator, the bundled model), and the error paths.
  add_test(NAME cli_evaluate_generation
    COMMAND ${FCM_SYSTEM_PYTHON} ${PROJECT_SOURCE_DIR}/tests/cli/test_evaluate_generation.py
      --binary $<TARGET_FILE:flowcomotion> --data-dir ${FCM_DATA_DIR})
  set_tests_properties(cli_evaluate_generation PROPERTIES TIMEOUT 600)
  # Kill-anywhere training (stages 1 and 3), a full disk during a checkpoint, a NaN stop, verified model files.
  add_test(NAME cli_reliability
    COMMAND ${FCM_SYSTEM_PYTHON} ${PROJECT_SOURCE_DIR}/tests/cli/reliability_test.py
      --binary $<TARGET_FILE:flowcomotion> --data-dir ${FCM_DATA_DIR})
  set_tests_properties(cli_reliability PROPERTIES TIMEOUT 600)
  # Every matrix kernel this CPU runs (FCM_ISA, --precision bf16) through generate with the bundled model.
  add_test(NAME cli_kernels
    COMMAND ${FCM_SYSTEM_PYTHON} ${PROJECT_SOURCE_DIR}/tests/cli/kernels_test.py --binary $<TARGET_FILE:flowcomotion>)
  set_tests_properties(cli_kernels PROPERTIES TIMEOUT 300)
  # train --threads N: the same checkpoint bit for bit at any N (packed kernels and Eigen's product).
  add_test(NAME cli_train_threads
    COMMAND ${FCM_SYSTEM_PYTHON} ${PROJECT_SOURCE_DIR}/tests/cli/train_threads_test.py
      --binary $<TARGET_FILE:flowcomotion> --data-dir ${FCM_DATA_DIR})
  set_tests_properties(cli_train_threads PROPERTIES TIMEOUT 600)
  # generate --prefix: continuing real clips with the bundled model (frames kept, seam, turns), error paths.
  add_test(NAME cli_control
    COMMAND ${FCM_SYSTEM_PYTHON} ${PROJECT_SOURCE_DIR}/tests/cli/control_test.py
      --binary $<TARGET_FILE:flowcomotion> --data-dir ${FCM_DATA_DIR})
  set_tests_properties(cli_control PROPERTIES TIMEOUT 300)
  # retarget and generate --target: motion on the Bandai, CMU and a Mixamo-named rig, maps, glTF, error paths.
  add_test(NAME cli_retarget
    COMMAND ${FCM_SYSTEM_PYTHON} ${PROJECT_SOURCE_DIR}/tests/cli/retarget_test.py
      --binary $<TARGET_FILE:flowcomotion> --data-dir ${FCM_DATA_DIR})
  set_tests_properties(cli_retarget PROPERTIES TIMEOUT 300)
  # mpirun -np 2 / 3 flowcomotion train: = micro-batches bit for bit, = the whole batch to tolerance, resume with
  # another rank count, a killed rank, a data error on one rank (docs/distributed.md).
  if(FCM_HAVE_MPI)
    find_program(FCM_MPIRUN NAMES mpirun mpiexec HINTS ${MPIEXEC_EXECUTABLE})
    add_test(NAME cli_parallel
      COMMAND ${FCM_SYSTEM_PYTHON} ${PROJECT_SOURCE_DIR}/tests/cli/parallel_test.py
        --binary $<TARGET_FILE:flowcomotion> --data-dir ${FCM_DATA_DIR} --mpirun ${FCM_MPIRUN})
    set_tests_properties(cli_parallel PROPERTIES TIMEOUT 900)
  endif()
  # The README's main job: scripts/demo.sh on a copy of the project (its own generate-only build), BVH and HTML out.
  add_test(NAME demo_first_motion
    COMMAND ${FCM_SYSTEM_PYTHON} ${PROJECT_SOURCE_DIR}/tests/cli/demo_test.py --source ${PROJECT_SOURCE_DIR})
  set_tests_properties(demo_first_motion PROPERTIES TIMEOUT 900)
  # A coupling and a solver of one's own: gradient-checked, trained (stages 1 and 3) and sampled through Model.
  add_test(NAME example_custom_component
    COMMAND custom_component --data ${FCM_DATA_DIR} --out ${CMAKE_CURRENT_BINARY_DIR}/custom-component-run --steps 30)
  set_tests_properties(example_custom_component PROPERTIES TIMEOUT 300)
endif()
