// flowcomotion reconstruct --model DIR [--skeleton ...] IN OUT.npy
//
// Encodes and decodes IN (a .bvh with --skeleton, joints or features .npy; common.cpp) with the run's stage 2
// model (stage 1 if there is none) and writes the recovered joints (T', 22, 3), T' = the number of feature
// frames (one fewer than joint frames). Also defines load_reconstructor, which evaluate shares.
#include "common.hpp"

#include "fcm/eval/reconstruction.hpp"
#include "fcm/io/checkpoint.hpp"
#include "fcm/motion/features.hpp"
#include "fcm/run/autoencoder.hpp"
#include "fcm/run/config.hpp"
#include "fcm/run/components.hpp"

namespace fcm_cli {

Reconstructor load_reconstructor(const fcm::run::TrainConfig& cfg, const fs::path& model_file) {
  return fcm::run::visit_representation<float>(cfg.representation, [&]<class R>(std::type_identity<R>) -> Reconstructor {
    auto model = std::make_shared<fcm::run::Autoencoder<R>>(cfg.model);
    fcm::load_module<float>(model_file, *model);
    const Index window = cfg.data.max_length;
    return [model, window](const fcm::motion::Normalizer& norm, const Matrix<double>& features) {
      return fcm::eval::reconstruct_clip(*model, norm, features, window);
    };
  });
}

namespace {

struct ReconstructArgs {
  std::string model, in, out;
  std::optional<std::string> skeleton;
};

void run_reconstruct(const ReconstructArgs& a) {
  check_output(a.out, {".npy"}, "joints must be written to a .npy file");
  const fs::path dir = a.model;
  const fs::path model_file = run_model_file(dir, "--model");
  const fcm::run::TrainConfig cfg = fcm::run::load_config(dir / "config.json");
  const fcm::motion::Normalizer norm = run_normalizer(dir, cfg.data.feat_bias);
  const Motion m = read_motion(a.in, a.skeleton, std::nullopt);
  Matrix<double> features;
  if (m.is_features) {
    features = m.values;
  } else {
    if (m.values.rows() < 2) throw fcm::FormatError(a.in + ": needs at least 2 frames of joints");
    features = joints_to_features(a.in, m.values, first_frame_pose(m.values));
  }
  const Reconstructor reconstruct = load_reconstructor(cfg, model_file);
  Matrix<double> rec;
  try {
    rec = reconstruct(norm, features).features;
  } catch (const fcm::ShapeError& e) {
    throw fcm::FormatError(std::string("the input cannot be reconstructed: ") + e.what());
  }
  write_joints_npy(a.out, fcm::motion::recover_from_ric(rec));
}

}  // namespace

void add_reconstruct(CLI::App& app) {
  auto a = std::make_shared<ReconstructArgs>();
  CLI::App* cmd = app.add_subcommand("reconstruct", "encode and decode IN with a trained model; write joints");
  add_model_option(*cmd, a->model);
  add_skeleton_option(*cmd, a->skeleton);
  add_input_option(*cmd, a->in);
  cmd->add_option("OUT", a->out, "output joints .npy of shape (T, 22, 3)")->required();
  cmd->callback([a] { run_reconstruct(*a); });
}

}  // namespace fcm_cli
