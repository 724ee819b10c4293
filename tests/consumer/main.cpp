// Builds against the installed package and composes a few modules; exits non-zero if they misbehave.
#include <fcm/fcm.hpp>

#include <cstdio>

int main() {
  fcm::Mlp<float> mlp(fcm::MlpConfig{8, 32, 8});
  fcm::initialize<float>(mlp, 7);
  fcm::Matrix<float> x = fcm::Matrix<float>::Ones(3, 8);
  fcm::Mlp<float>::Context ctx;
  const fcm::Matrix<float> y = mlp.forward(x, &ctx);
  const fcm::Matrix<float> dx = mlp.backward(ctx, fcm::Matrix<float>::Ones(3, 8));
  const auto n = fcm::parameter_count<float>(mlp);
  std::printf("consumer: %ld parameters, y %ldx%ld\n", static_cast<long>(n), static_cast<long>(y.rows()),
              static_cast<long>(y.cols()));
  return (n == 8 * 32 + 32 + 32 * 8 + 8 && y.rows() == 3 && dx.cols() == 8 && y.allFinite()) ? 0 : 1;
}
