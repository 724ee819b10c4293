// Motion on other rigs (docs/retarget.md): retargeting a real clip onto the Bandai and CMU rigs, the rig
// map, and writing BVH and glTF, per clip. Real data from FCM_DATA_DIR (default: the configured
// ../shared/data); the clip is 7 s of Bandai walking (210 frames at 30 fps, 140 at the model's 20 fps).
//   build/bench/fcm_bench_motion --benchmark_repetitions=5 --benchmark_report_aggregates_only=true
#include <fcm/motion/bvh.hpp>
#include <fcm/motion/bvh_export.hpp>
#include <fcm/motion/bvh_map.hpp>
#include <fcm/motion/gltf_export.hpp>
#include <fcm/motion/retarget.hpp>

#include <benchmark/benchmark.h>

#include <cstdlib>
#include <filesystem>
#include <string>

#ifndef FCM_BENCH_DATA_DIR
#define FCM_BENCH_DATA_DIR ""
#endif

namespace {

namespace fs = std::filesystem;
using namespace fcm::motion;

fs::path data_dir() {
  const char* v = std::getenv("FCM_DATA_DIR");
  return (v && *v) ? fs::path(v) : fs::path(FCM_BENCH_DATA_DIR);
}

struct Inputs {
  Bvh bandai, cmu;
  fcm::Matrix<double> joints;  // the walk as SMPL-22 at 20 fps
  Inputs() {
    const fs::path walk = data_dir() / "bandai" / "dataset-2" / "data" / "dataset-2_walk-turn-right_masculine_007.bvh";
    bandai = read_bvh(walk);
    cmu = read_bvh(data_dir() / "cmu" / "bvh" / "01_01.bvh");
    joints = import_smpl22(bandai, bandai_joint_map()).joints;
  }
};
const Inputs& inputs() {
  static const Inputs in;
  return in;
}

void frames_counter(benchmark::State& state, fcm::Index frames) {
  state.counters["frames/s"] = benchmark::Counter(static_cast<double>(frames), benchmark::Counter::kIsIterationInvariantRate);
}

void BM_auto_rig_map_cmu(benchmark::State& state) {
  for (auto _ : state) benchmark::DoNotOptimize(auto_rig_map(inputs().cmu));
}
BENCHMARK(BM_auto_rig_map_cmu)->Unit(benchmark::kMicrosecond);

// The 140-frame walk onto a rig at the given rate (0: the rig's own, 30 for Bandai, 120 for CMU).
void BM_retarget(benchmark::State& state, bool cmu, double fps) {
  const Bvh& rig = cmu ? inputs().cmu : inputs().bandai;
  const RigMap map = auto_rig_map(rig);
  RetargetOptions opt;
  opt.fps = fps;
  fcm::Index frames = 0;
  for (auto _ : state) {
    RetargetResult r = retarget(inputs().joints, rig, map, opt);
    frames = r.bvh.frames();
    benchmark::DoNotOptimize(r.bvh.motion.data());
  }
  frames_counter(state, frames);
}
BENCHMARK_CAPTURE(BM_retarget, bandai_30fps, false, 0.0)->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_retarget, cmu_20fps, true, 20.0)->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_retarget, cmu_120fps, true, 0.0)->Unit(benchmark::kMillisecond);

void BM_smpl22_bvh_export(benchmark::State& state) {
  for (auto _ : state) benchmark::DoNotOptimize(format_smpl22_bvh(inputs().joints));
  frames_counter(state, inputs().joints.rows());
}
BENCHMARK(BM_smpl22_bvh_export)->Unit(benchmark::kMillisecond);

void BM_glb_export(benchmark::State& state, bool cmu) {
  const Bvh animated = cmu ? retarget(inputs().joints, inputs().cmu, auto_rig_map(inputs().cmu)).bvh : smpl22_to_bvh(inputs().joints);
  GltfOptions opt;
  opt.unit = cmu ? cmu_joint_map().unit_scale : 1.0;
  for (auto _ : state) benchmark::DoNotOptimize(format_glb(animated, opt));
  frames_counter(state, animated.frames());
}
BENCHMARK_CAPTURE(BM_glb_export, smpl22_20fps, false)->Unit(benchmark::kMillisecond);
BENCHMARK_CAPTURE(BM_glb_export, cmu_120fps, true)->Unit(benchmark::kMillisecond);

}  // namespace
