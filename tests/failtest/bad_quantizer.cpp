// Compile-failure test: a quantiser whose backward forgets the commitment weight, put in the Quantizer slot
// of fcm::Hybrid, must stop the build with fcm's sentence naming the slot and the expected signature (see
// include/fcm/repr/concepts.hpp). Built twice by ctest: as is (must compile) and with -DFCM_SHOULD_FAIL
// (must fail, printing the message).
#include <fcm/repr/representation.hpp>

struct TinyQuantizerOutput {
  fcm::Matrix<float> z_q;
  float commit_loss = 0.0f;
};

struct TinyQuantizerConfig {
  fcm::Index code_dim = 64;
};

struct TinyQuantizer {
  using Config = TinyQuantizerConfig;
  struct Context {};
  explicit TinyQuantizer(const Config& cfg = {}) : cfg_(cfg) {}
  TinyQuantizerOutput forward(const fcm::Matrix<float>& z_e, const fcm::Padding&, fcm::Rng*, Context*) const {
    return {z_e, 0.0f};
  }
#ifdef FCM_SHOULD_FAIL
  fcm::Matrix<float> backward(const Context&, const fcm::Matrix<float>& dz_q) const { return dz_q; }
#else
  fcm::Matrix<float> backward(const Context&, const fcm::Matrix<float>& dz_q, double) const { return dz_q; }
#endif
  void update_codebook(const Context&, fcm::Rng&) {}
  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}
  const Config& config() const { return cfg_; }

 private:
  Config cfg_;
};

int main() {
  fcm::Hybrid<TinyQuantizer, fcm::GaussianBranch<float>, fcm::ConcatCoupling<float>> rep;
  return static_cast<int>(rep.out_dim()) - 256;
}
