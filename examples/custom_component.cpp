// Components of one's own through the library's open slots, end to end, without editing the library:
//
//   ScaledTokenCoupling  z = [w * z_q | z_c], a learned scale per token dimension: a coupling of one's own in
//                        fcm::Hybrid's Coupling slot (next to the paper's residual MLP and the plain concat),
//                        gradient-checked in double precision with the library's checker (fcm/testing).
//   Ralston              Ralston's second-order Runge-Kutta step: a solver of one's own in FlowMatching.
//
// It trains stage 1 (the representation with the coupling) and stage 3 (the flow head) of a tiny run with the
// library's trainers on real Bandai-Namco clips, writes the run directory the CLI would, loads it as
// fcm::Model<MyRepr, OrbitBlock<float>, FlowMatching<Ralston>> and generates a motion. The only link to the
// library's bookkeeping is fcm::run::component_name: the name the run records for MyRepr.
//
//   custom_component --data ../shared/data [--out DIR] [--steps N]
// (tests/CMakeLists.txt runs it as a test with a few steps.)
#include "fcm/data/bandai.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/io/checkpoint.hpp"
#include "fcm/io/npy.hpp"
#include "fcm/model.hpp"
#include "fcm/testing/gradcheck.hpp"
#include "fcm/train/flow_stage.hpp"
#include "fcm/train/trainer.hpp"

#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <map>
#include <string>

namespace fs = std::filesystem;

// ---- a coupling of one's own ----------------------------------------------------------------------------------
struct ScaledTokenCouplingConfig {
  fcm::Index token_dim = 64;  // Hybrid's config sets both widths (detail::coupling_config)
  fcm::Index latent_dim = 192;
};

template <class T>
class ScaledTokenCoupling {
 public:
  using Scalar = T;
  using Config = ScaledTokenCouplingConfig;
  struct Context {
    fcm::Matrix<T> z_q;  // what backward needs: dw = sum over rows of z_q * dz_tokens
  };

  explicit ScaledTokenCoupling(const Config& cfg = {}) : cfg_(cfg), w_("w", {1, cfg.token_dim}, fcm::Init::ones()) {}

  // z_q [N, dq], z_c [N, dc] -> z [N, dq + dc]
  fcm::Matrix<T> forward(const fcm::Matrix<T>& z_q, const fcm::Matrix<T>& z_c, Context* ctx = nullptr) const {
    fcm::require_shape("ScaledTokenCoupling z_q", z_q.rows(), z_q.cols(), -1, cfg_.token_dim);
    fcm::require_shape("ScaledTokenCoupling z_c", z_c.rows(), z_c.cols(), z_q.rows(), cfg_.latent_dim);
    fcm::Matrix<T> z(z_q.rows(), out_dim());
    z.leftCols(cfg_.token_dim) = (z_q.array().rowwise() * w_.value.row(0).array()).matrix();
    z.rightCols(cfg_.latent_dim) = z_c;
    if (ctx) ctx->z_q = z_q;
    return z;
  }
  // dz [N, dq + dc] -> {dz_q, dz_c}; adds dw.
  fcm::CouplingGrads<T> backward(const Context& ctx, const fcm::Matrix<T>& dz) {
    const auto dtok = dz.leftCols(cfg_.token_dim);
    w_.grad += (ctx.z_q.array() * dtok.array()).colwise().sum().matrix();
    return {(dtok.array().rowwise() * w_.value.row(0).array()).matrix(), dz.rightCols(cfg_.latent_dim)};
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    f(prefix + w_.name, w_);
  }
  const Config& config() const { return cfg_; }
  fcm::Index token_dim() const { return cfg_.token_dim; }
  fcm::Index latent_dim() const { return cfg_.latent_dim; }
  fcm::Index out_dim() const { return cfg_.token_dim + cfg_.latent_dim; }

 private:
  Config cfg_;
  fcm::Parameter<T> w_;
};

using MyRepr = fcm::Hybrid<fcm::MultiScaleRvq<float>, fcm::GaussianBranch<float>, ScaledTokenCoupling<float>>;

// The name a run directory records for MyRepr; Model::load checks it.
template <>
struct fcm::run::component_name<MyRepr> {
  static constexpr std::string_view value = "scaled_token_hybrid";
};

// ---- a solver of one's own --------------------------------------------------------------------------------------
// Ralston: k1 = v(z, t), k2 = v(z + 2/3 h k1, t + 2/3 h), z += h (k1 / 4 + 3 k2 / 4).
struct Ralston {
  using Scalar = float;
  static constexpr int order = 2;
  static constexpr int evaluations = 2;
  static constexpr const char* name = "ralston";

  void reserve(fcm::Index rows, fcm::Index cols) {
    k1_.resize(rows, cols);
    k2_.resize(rows, cols);
    probe_.resize(rows, cols);
  }
  template <class F>
  void step(F&& velocity, fcm::Matrix<float>& z, float t, float h) {
    velocity(z, t, k1_);
    probe_ = z + (2.0f / 3.0f * h) * k1_;
    velocity(probe_, t + 2.0f / 3.0f * h, k2_);
    z += h * (0.25f * k1_ + 0.75f * k2_);
  }

 private:
  fcm::Matrix<float> k1_, k2_, probe_;
};

namespace {

int fail(const std::string& what) {
  std::fprintf(stderr, "custom_component: %s\n", what.c_str());
  return 1;
}

}  // namespace

int main(int argc, char** argv) {
  std::map<std::string, std::string> opt = {{"--steps", "40"}};
  for (int i = 1; i + 1 < argc; i += 2) opt[argv[i]] = argv[i + 1];
  if (!opt.count("--data")) return fail("usage: custom_component --data DATA_ROOT [--out DIR] [--steps N]");
  const fs::path data = opt["--data"];
  const fs::path out = opt.count("--out") ? fs::path(opt["--out"]) : fs::temp_directory_path() / "fcm-custom-component";
  const std::int64_t steps = std::atol(opt["--steps"].c_str());
  try {
    // 1. The coupling's backward agrees with finite differences (double precision), as every layer must.
    {
      ScaledTokenCoupling<double> c({3, 2});
      fcm::for_each_parameter<double>(c, [](const std::string&, fcm::Parameter<double>& p) {
        p.value = fcm::testing::random_matrix(p.value.rows(), p.value.cols(), 4);
      });
      using Ctx = ScaledTokenCoupling<double>::Context;
      const fcm::testing::GradCheckReport r = fcm::testing::check_gradients(
          c, {fcm::testing::random_matrix(5, 3, 1), fcm::testing::random_matrix(5, 2, 2)},
          [&](const std::vector<fcm::Matrix<double>>& in) {
            Ctx ctx;
            fcm::Matrix<double> z = c.forward(in[0], in[1], &ctx);
            return std::pair<fcm::Matrix<double>, Ctx>(std::move(z), std::move(ctx));
          },
          [&](const Ctx& ctx, const fcm::Matrix<double>& dz) {
            auto g = c.backward(ctx, dz);
            return std::vector<fcm::Matrix<double>>{g.dz_q, g.dz_c};
          });
      if (!r.ok) return fail("ScaledTokenCoupling gradient check failed:\n" + r.message);
      std::printf("gradient check of ScaledTokenCoupling: ok (%ld values, max abs error %.2e)\n", static_cast<long>(r.checked), r.max_abs_error);
    }

    // 2. A tiny run directory trained with it: config.json, Mean/Std, stage1/, stage3/.
    namespace tr = fcm::train;
    tr::TrainConfig cfg;
    cfg.representation = std::string(fcm::run::name_of<MyRepr>());
    cfg.seed = 3;
    cfg.model.d_model = 16, cfg.model.layers = 1, cfg.model.heads = 2, cfg.model.mlp_hidden = 32;
    cfg.model.max_latent_len = 32, cfg.model.token_dim = 8, cfg.model.latent_dim = 8;
    cfg.model.codebook_size = 32, cfg.model.scales = {4, 2, 1};
    cfg.loss.distill = 0;  // keeps the example short; the trainer runs it as for the library's hybrid
    cfg.optim.steps = steps, cfg.optim.warmup_steps = 5, cfg.optim.lr = 2e-3;
    cfg.data.batch_size = 4, cfg.data.max_length = 64;
    cfg.flow.d_model = 32, cfg.flow.depth = 2, cfg.flow.heads = 4, cfg.flow.mlp_ratio = 2, cfg.flow.max_len = 32;
    cfg.flow.text.dim = 16, cfg.flow.text.layers = 1, cfg.flow.text.heads = 2;
    cfg.flow.optim.steps = steps, cfg.flow.optim.warmup_steps = 5, cfg.flow.optim.lr = 2e-3;
    cfg.flow.batch_size = 4, cfg.flow.max_length = 64, cfg.flow.sample_steps = 10, cfg.flow.solver = "euler";
    cfg.log.every = 1000, cfg.log.checkpoint_every = 0;
    fcm::run::validate(cfg);

    std::vector<fcm::data::BandaiClip> clips =
        fcm::data::bandai_subset(fcm::data::list_bandai_corpus(data / "bandai"), fcm::data::Split::train);
    if (clips.size() > 12) clips.resize(12);
    if (clips.empty()) return fail("no Bandai-Namco training clips under " + (data / "bandai").string());
    const fcm::data::BandaiDataset ds(clips, tr::bandai_clip_features, fcm::data::BandaiDatasetConfig{0, 4, fcm::kVaeMinFrames});
    const fs::path stats = data / "humanml3d";  // the HumanML3D statistics, as the tests use
    const fcm::motion::Normalizer plain = fcm::motion::Normalizer::load(stats / "Mean.npy", stats / "Std.npy");
    const fcm::motion::Normalizer norm = plain.with_feature_bias(cfg.data.feat_bias);
    fs::remove_all(out);
    fs::create_directories(out);
    fcm::write_file_atomically(out / "config.json", tr::to_json(cfg).dump(2) + "\n");
    fcm::save_npy(out / "Mean.npy", plain.mean().cast<float>().eval(), {fcm::motion::kFeatureDim});
    fcm::save_npy(out / "Std.npy", plain.stddev().cast<float>().eval(), {fcm::motion::kFeatureDim});

    fcm::data::BatchConfig bc;
    bc.batch_size = cfg.data.batch_size;
    bc.crop.max_length = cfg.data.max_length;
    bc.seed = 1;
    const fcm::data::Batcher<fcm::data::BandaiDataset> batches(ds, bc, &norm);
    tr::Autoencoder<MyRepr> ae(cfg.model);
    fcm::initialize<float>(ae, cfg.seed);
    const fcm::KinematicLoss<float> loss(cfg.loss.stage1, norm);
    tr::Trainer<MyRepr, fcm::data::BandaiDataset> stage1(cfg, 1, ae, batches, loss);
    double first = 0, last = 0;
    for (std::int64_t k = 0; k < cfg.optim.steps; ++k) {
      last = stage1.train_step().losses.total;
      if (k == 0) first = last;
    }
    stage1.save(out / "stage1");
    std::printf("stage 1 (%s): loss %.4f -> %.4f over %lld steps\n", fcm::run::name_of<MyRepr>().data(), first, last,
                static_cast<long long>(cfg.optim.steps));

    bc.batch_size = cfg.flow.batch_size;
    bc.crop.max_length = cfg.flow.max_length;
    bc.seed = 2;
    const fcm::data::Batcher<fcm::data::BandaiDataset> flow_batches(ds, bc, &norm);
    const tr::LatentEncoder<float> encode = tr::frozen_encoder(ae);
    tr::FlowHead<fcm::OrbitBlock<float>> head(tr::build_vocabulary(tr::all_captions(ds, 4), cfg.flow), cfg.flow,
                                              cfg.model.z_dim());
    fcm::initialize<float>(head, 5);
    const auto [mean, sd] = tr::latent_statistics<float>(encode, cfg.model.z_dim(), flow_batches);
    head.set_latent_statistics(mean, sd);
    tr::FlowTrainer<fcm::OrbitBlock<float>, fcm::data::BandaiDataset> stage3(cfg, encode, head, flow_batches);
    fs::create_directories(out / "stage3");
    fcm::write_file_atomically(out / "stage3" / "config.json", tr::to_json(cfg).dump(2) + "\n");
    for (std::int64_t k = 0; k < cfg.flow.optim.steps; ++k) {
      last = stage3.train_step().loss;
      if (k == 0) first = last;
    }
    stage3.save(out / "stage3");
    std::printf("stage 3 (flow head): loss %.4f -> %.4f over %lld steps\n", first, last,
                static_cast<long long>(cfg.flow.optim.steps));

    // 3. The run loads as the model type of one's own and generates.
    using MyModel = fcm::Model<MyRepr, fcm::OrbitBlock<float>, fcm::FlowMatching<Ralston>>;
    const MyModel model = MyModel::load(out);
    const fcm::Generated g = model.generate("a person walks forward", 48, 7);
    if (g.joints.rows() != 48 || !g.joints.allFinite()) return fail("the generated motion is not 48 finite frames");
    std::printf("generated %ld frames with %s: %s\n", static_cast<long>(g.joints.rows()), MyModel::generator_name().c_str(),
                out.c_str());
    // The library's own hybrid refuses the run, naming both representations.
    try {
      (void)fcm::PaperOrbit::load(out);
      return fail("PaperOrbit loaded a run of another representation");
    } catch (const fcm::ConfigError& e) {
      std::printf("PaperOrbit refuses it: %s\n", e.what());
    }
    return 0;
  } catch (const std::exception& e) {
    return fail(e.what());
  }
}
