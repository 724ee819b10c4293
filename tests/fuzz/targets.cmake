# The fuzz targets of targets.hpp, for the libFuzzer build (fuzz/CMakeLists.txt) and ctest's replay of the
# kept corpora (tests/CMakeLists.txt). A target missing here has no replay test; one missing in targets.hpp
# makes its replay test fail ("unknown target").
set(FCM_FUZZ_TARGETS bvh npy safetensors train_config humanml3d_text vocabulary captions_json)
