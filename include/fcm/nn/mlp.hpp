// The transformer feed-forward: Linear(in -> hidden) -> GELU -> Linear(hidden -> out).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/nn/activation.hpp"
#include "fcm/nn/linear.hpp"

#include <string>

namespace fcm::inline FCM_ABI {

struct MlpConfig {
  Index in = 0;
  Index hidden = 0;
  Index out = 0;  // 0 = same as in
  GeluForm activation = GeluForm::Tanh;
  bool zero_init_output = false;
};

template <class T>
class Mlp {
 public:
  struct Context {
    typename Linear<T>::Context fc1;
    typename Gelu<T>::Context act;
    typename Linear<T>::Context fc2;
  };

  Mlp() = default;
  explicit Mlp(const MlpConfig& cfg)
      : cfg_(cfg),
        fc1_(LinearConfig{cfg.in, cfg.hidden}),
        act_(cfg.activation),
        fc2_(LinearConfig{cfg.hidden, cfg.out ? cfg.out : cfg.in, true, cfg.zero_init_output}) {}

  // x [N, in] -> [N, out]
  Matrix<T> forward(const Matrix<T>& x, Context* ctx = nullptr) const {
    return fc2_.forward(act_.forward(fc1_.forward(x, ctx ? &ctx->fc1 : nullptr), ctx ? &ctx->act : nullptr),
                        ctx ? &ctx->fc2 : nullptr);
  }
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy) {
    return fc1_.backward(ctx.fc1, act_.backward(ctx.act, fc2_.backward(ctx.fc2, dy)));
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    fc1_.visit_parameters(f, prefix + "fc1.");
    fc2_.visit_parameters(f, prefix + "fc2.");
  }
  const MlpConfig& config() const { return cfg_; }
  Linear<T>& fc1() { return fc1_; }
  Linear<T>& fc2() { return fc2_; }
  const Linear<T>& fc1() const { return fc1_; }
  const Linear<T>& fc2() const { return fc2_; }
  const Gelu<T>& activation() const { return act_; }

 private:
  MlpConfig cfg_;
  Linear<T> fc1_;
  Gelu<T> act_;
  Linear<T> fc2_;
};

}  // namespace fcm
