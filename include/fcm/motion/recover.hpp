// Differentiable HumanML3D features -> joint positions (recover_from_ric), for the FK / global-trajectory
// losses: forward on a padded batch and the exact backward.
//
// Per sample, with X its valid rows (README "recover_from_ric"):
//   theta[t] = sum_{k<t} X[k, 0]                the yaw quaternion (cos theta, 0, sin theta, 0), i.e. a
//   phi[t]   = 2 theta[t]                       rotation by phi about +Y (dim 0 holds half-angles)
//   R^-1(phi) v = (v.x cos phi - v.z sin phi, v.y, v.x sin phi + v.z cos phi)   (= rot(q^-1, v))
//   r[t]     = sum_{k=1..t} R^-1(phi[k]) (X[k-1, 1], 0, X[k-1, 2])   (r[0] = 0)
//   J[t, 0]  = (r[t].x, X[t, 3], r[t].z)
//   J[t, j]  = R^-1(phi[t]) X[t, ric_j] + (r[t].x, 0, r[t].z)      j = 1..21
// The cumulative sums run per sample along time, never across samples; padded rows output 0 and receive
// no gradient. An unpadded batch of B clips of T frames is Padding::full(B, T). The root trajectory and angles are accumulated in double whatever T is: they are long sums,
// where float rounding would drift with the clip length.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/motion/skeleton.hpp"

#include <cmath>
#include <string>
#include <vector>

namespace fcm::inline FCM_ABI::motion {

template <class T>
class FeaturesToJoints {
 public:
  // Feature columns the map reads: dims 0..66 (root block and ric); the 6D, velocity and contact dims
  // do not influence the joints and get zero gradient.
  static constexpr Index kUsedDims = 67;
  static constexpr Index kInDim = 263;
  static constexpr Index kOutDim = 3 * kNumJoints;

  struct Context {
    Padding pad;
    Matrix<T> used;               // [B*T, 67] the input's first 67 dims
    std::vector<double> cos_phi;  // [B*T] per row
    std::vector<double> sin_phi;
  };

  // x [B*T, 263] (not normalised) with pad -> joints [B*T, 66] (joint-major x, y, z).
  Matrix<T> forward(const Matrix<T>& x, const Padding& pad, Context* ctx = nullptr) const {
    require_shape("FeaturesToJoints.forward features", x.rows(), x.cols(), -1, kInDim);
    pad.check_rows("FeaturesToJoints.forward features", x.rows());
    Matrix<T> y = Matrix<T>::Zero(x.rows(), kOutDim);
    std::vector<double> cs(static_cast<size_t>(x.rows()), 1.0), sn(static_cast<size_t>(x.rows()), 0.0);
    for (Index b = 0; b < pad.batch; ++b) {
      const Index base = b * pad.time;
      double theta = 0, rx = 0, rz = 0;
      for (Index t = 0; t < pad.length(b); ++t) {
        const Index row = base + t;
        if (t > 0) theta += static_cast<double>(x(row - 1, 0));
        const double c = std::cos(2 * theta), s = std::sin(2 * theta);
        cs[static_cast<size_t>(row)] = c;
        sn[static_cast<size_t>(row)] = s;
        if (t > 0) {
          const double vx = static_cast<double>(x(row - 1, 1)), vz = static_cast<double>(x(row - 1, 2));
          rx += vx * c - vz * s;
          rz += vx * s + vz * c;
        }
        y(row, 0) = static_cast<T>(rx);
        y(row, 1) = x(row, 3);
        y(row, 2) = static_cast<T>(rz);
        for (Index j = 1; j < kNumJoints; ++j) {
          const Index in = 4 + 3 * (j - 1);
          const double vx = static_cast<double>(x(row, in)), vz = static_cast<double>(x(row, in + 2));
          y(row, 3 * j) = static_cast<T>(vx * c - vz * s + rx);
          y(row, 3 * j + 1) = x(row, in + 1);
          y(row, 3 * j + 2) = static_cast<T>(vx * s + vz * c + rz);
        }
      }
    }
    if (ctx) {
      ctx->pad = pad;
      ctx->used = x.leftCols(kUsedDims);
      ctx->cos_phi = std::move(cs);
      ctx->sin_phi = std::move(sn);
    }
    return y;
  }

  // dy [B*T, 66] -> dfeatures [B*T, 263].
  Matrix<T> backward(const Context& ctx, const Matrix<T>& dy) const {
    const Padding& pad = ctx.pad;
    require_shape("FeaturesToJoints.backward gradient", dy.rows(), dy.cols(), pad.rows(), kOutDim);
    const Matrix<T>& x = ctx.used;
    Matrix<T> dx = Matrix<T>::Zero(pad.rows(), kInDim);
    std::vector<double> dphi(static_cast<size_t>(pad.time)), gx(static_cast<size_t>(pad.time)),
        gz(static_cast<size_t>(pad.time));
    for (Index b = 0; b < pad.batch; ++b) {
      const Index base = b * pad.time, len = pad.length(b);
      for (Index t = 0; t < len; ++t) {
        const Index row = base + t;
        const double c = ctx.cos_phi[static_cast<size_t>(row)], s = ctx.sin_phi[static_cast<size_t>(row)];
        double ax = static_cast<double>(dy(row, 0)), az = static_cast<double>(dy(row, 2)), dp = 0;
        dx(row, 3) = dy(row, 1);
        for (Index j = 1; j < kNumJoints; ++j) {
          const Index in = 4 + 3 * (j - 1);
          const double ux = static_cast<double>(dy(row, 3 * j)), uz = static_cast<double>(dy(row, 3 * j + 2));
          const double vx = static_cast<double>(x(row, in)), vz = static_cast<double>(x(row, in + 2));
          ax += ux;
          az += uz;
          dx(row, in) = static_cast<T>(ux * c + uz * s);  // R^-T d = R(phi) d
          dx(row, in + 1) = dy(row, 3 * j + 1);
          dx(row, in + 2) = static_cast<T>(-ux * s + uz * c);
          dp += ux * (-vx * s - vz * c) + uz * (vx * c - vz * s);
        }
        gx[static_cast<size_t>(t)] = ax;
        gz[static_cast<size_t>(t)] = az;
        dphi[static_cast<size_t>(t)] = dp;
      }
      // r[t] sums the increments k <= t, so increment k collects the root gradients of every t >= k.
      double accx = 0, accz = 0, accphi = 0;
      for (Index t = len - 1; t >= 1; --t) {
        const Index row = base + t;
        const double c = ctx.cos_phi[static_cast<size_t>(row)], s = ctx.sin_phi[static_cast<size_t>(row)];
        accx += gx[static_cast<size_t>(t)];
        accz += gz[static_cast<size_t>(t)];
        const double vx = static_cast<double>(x(row - 1, 1)), vz = static_cast<double>(x(row - 1, 2));
        dx(row - 1, 1) = static_cast<T>(accx * c + accz * s);
        dx(row - 1, 2) = static_cast<T>(-accx * s + accz * c);
        // phi[t] = 2 sum_{k<t} X[k, 0]: X[t-1, 0] collects twice the angle gradients of every frame >= t.
        accphi += dphi[static_cast<size_t>(t)] + accx * (-vx * s - vz * c) + accz * (vx * c - vz * s);
        dx(row - 1, 0) = static_cast<T>(2 * accphi);
      }
    }
    return dx;
  }

  template <class F>
  void visit_parameters(F&&, const std::string& = "") {}
};

}  // namespace fcm::motion
