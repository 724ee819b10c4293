// Quaternions (w, x, y, z), rotation matrices and the 6D rotation representation, as HumanML3D defines
// them (common/quaternion.py; shared/golden/humanml3d/README.md "Conventions"). Templated on the scalar.
//
//   a * b          Hamilton product; rotate(a * b, v) == rotate(a, rotate(b, v))
//   rotate(q, v)   v + 2 (w (u x v) + u x (u x v)), u = (x, y, z): the rotation q v q^-1 of a unit q
//   between(a, b)  normalise(|a||b| + a.b, a x b): the shortest arc taking direction a to direction b, w >= 0
//   to_cont6d(M)   (M00, M10, M20, M01, M11, M21): the first column, then the second (Zhou et al. 2019)
//   cont6d_to_matrix   Gram-Schmidt: x = unit(a1), z = unit(x x a2), y = z x x, M = [x y z]
#pragma once

#include "fcm/core/abi.hpp"

#include <Eigen/Core>
#include <Eigen/Geometry>

#include <cmath>
#include <limits>
#include <type_traits>

namespace fcm::inline FCM_ABI::motion {

template <class T>
using Vec3 = Eigen::Matrix<T, 3, 1>;
template <class T>
using Mat3 = Eigen::Matrix<T, 3, 3>;
template <class T>
using Vec6 = Eigen::Matrix<T, 6, 1>;

template <class T>
struct Quat {
  T w = T(1), x = T(0), y = T(0), z = T(0);

  constexpr Quat() = default;
  constexpr Quat(T w_, T x_, T y_, T z_) : w(w_), x(x_), y(y_), z(z_) {}

  static constexpr Quat identity() { return Quat(); }
  Vec3<T> vec() const { return Vec3<T>(x, y, z); }
  T squared_norm() const { return w * w + x * x + y * y + z * z; }
  T norm() const { return std::sqrt(squared_norm()); }
  template <class U>
  Quat<U> cast() const {
    return Quat<U>(static_cast<U>(w), static_cast<U>(x), static_cast<U>(y), static_cast<U>(z));
  }
};

// Hamilton product.
template <class T>
Quat<T> operator*(const Quat<T>& a, const Quat<T>& b) {
  return Quat<T>(a.w * b.w - a.x * b.x - a.y * b.y - a.z * b.z,  //
                 a.w * b.x + a.x * b.w + a.y * b.z - a.z * b.y,  //
                 a.w * b.y - a.x * b.z + a.y * b.w + a.z * b.x,  //
                 a.w * b.z + a.x * b.y - a.y * b.x + a.z * b.w);
}

template <class T>
Quat<T> conjugate(const Quat<T>& q) {
  return Quat<T>(q.w, -q.x, -q.y, -q.z);
}

// The true inverse (conjugate / |q|^2). For the unit quaternions of HumanML3D it equals the conjugate,
// which is what the original's qinv computes.
template <class T>
Quat<T> inverse(const Quat<T>& q) {
  const T n2 = q.squared_norm();
  return Quat<T>(q.w / n2, -q.x / n2, -q.y / n2, -q.z / n2);
}

template <class T>
Quat<T> normalized(const Quat<T>& q) {
  const T n = q.norm();
  return Quat<T>(q.w / n, q.x / n, q.y / n, q.z / n);
}

// q v q^-1 for a unit q, in HumanML3D's form (qrot).
template <class T>
Vec3<T> rotate(const Quat<T>& q, const std::type_identity_t<Vec3<T>>& v) {
  const Vec3<T> u = q.vec();
  const Vec3<T> uv = u.cross(v);
  const Vec3<T> uuv = u.cross(uv);
  return v + T(2) * (q.w * uv + uuv);
}

// Shortest-arc rotation taking direction a to direction b (neither needs unit length); w >= 0.
// HumanML3D's qbetween is NaN when a = -b exactly; here that case returns the half turn about an axis
// perpendicular to a (still w = 0 >= 0), so callers get a valid rotation. A zero vector gives NaN.
template <class T>
Quat<T> between(const std::type_identity_t<Vec3<T>>& a, const std::type_identity_t<Vec3<T>>& b) {
  const T na = a.norm(), nb = b.norm();
  const Vec3<T> c = a.cross(b);
  Quat<T> q(na * nb + a.dot(b), c.x(), c.y(), c.z());
  const T n = q.norm();
  if (n > T(0)) return Quat<T>(q.w / n, q.x / n, q.y / n, q.z / n);
  if (na > T(0) && nb > T(0)) {
    // a = -b: any axis perpendicular to a works; cross with the coordinate axis least aligned with a.
    Vec3<T> e = Vec3<T>::Zero();
    Eigen::Index k = 0;
    a.cwiseAbs().minCoeff(&k);
    e[k] = T(1);
    const Vec3<T> axis = a.cross(e).normalized();
    return Quat<T>(T(0), axis.x(), axis.y(), axis.z());
  }
  const T nan = std::numeric_limits<T>::quiet_NaN();
  return Quat<T>(nan, nan, nan, nan);
}
// The scalar deduced from the arguments, which may be Eigen expressions.
template <class DA, class DB>
Quat<typename DA::Scalar> between(const Eigen::MatrixBase<DA>& a, const Eigen::MatrixBase<DB>& b) {
  using T = typename DA::Scalar;
  return between<T>(Vec3<T>(a), Vec3<T>(b));
}

// The rotation matrix of q (q is normalised first, like pytorch3d / HumanML3D's quaternion_to_matrix).
template <class T>
Mat3<T> to_matrix(const Quat<T>& q) {
  const T s = T(2) / q.squared_norm();
  const T w = q.w, x = q.x, y = q.y, z = q.z;
  Mat3<T> m;
  m << T(1) - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w),  //
      s * (x * y + z * w), T(1) - s * (x * x + z * z), s * (y * z - x * w),  //
      s * (x * z - y * w), s * (y * z + x * w), T(1) - s * (x * x + y * y);
  return m;
}

// The unit quaternion of a rotation matrix, with w >= 0 (Shepperd's method: the largest of the four
// diagonal combinations is taken as the pivot, so it is accurate for every rotation).
template <class T>
Quat<T> from_matrix(const Mat3<T>& m) {
  const T tr = m(0, 0) + m(1, 1) + m(2, 2);
  Quat<T> q;
  if (tr >= m(0, 0) && tr >= m(1, 1) && tr >= m(2, 2)) {
    const T r = std::sqrt(T(1) + tr);
    const T s = T(0.5) / r;
    q = Quat<T>(T(0.5) * r, (m(2, 1) - m(1, 2)) * s, (m(0, 2) - m(2, 0)) * s, (m(1, 0) - m(0, 1)) * s);
  } else if (m(0, 0) >= m(1, 1) && m(0, 0) >= m(2, 2)) {
    const T r = std::sqrt(T(1) + m(0, 0) - m(1, 1) - m(2, 2));
    const T s = T(0.5) / r;
    q = Quat<T>((m(2, 1) - m(1, 2)) * s, T(0.5) * r, (m(0, 1) + m(1, 0)) * s, (m(0, 2) + m(2, 0)) * s);
  } else if (m(1, 1) >= m(2, 2)) {
    const T r = std::sqrt(T(1) - m(0, 0) + m(1, 1) - m(2, 2));
    const T s = T(0.5) / r;
    q = Quat<T>((m(0, 2) - m(2, 0)) * s, (m(0, 1) + m(1, 0)) * s, T(0.5) * r, (m(1, 2) + m(2, 1)) * s);
  } else {
    const T r = std::sqrt(T(1) - m(0, 0) - m(1, 1) + m(2, 2));
    const T s = T(0.5) / r;
    q = Quat<T>((m(1, 0) - m(0, 1)) * s, (m(0, 2) + m(2, 0)) * s, (m(1, 2) + m(2, 1)) * s, T(0.5) * r);
  }
  if (q.w < T(0)) q = Quat<T>(-q.w, -q.x, -q.y, -q.z);
  return normalized(q);
}

// The 6D representation: first column, then second column of M (HumanML3D's quaternion_to_cont6d order).
template <class T>
Vec6<T> to_cont6d(const Mat3<T>& m) {
  Vec6<T> r;
  r << m(0, 0), m(1, 0), m(2, 0), m(0, 1), m(1, 1), m(2, 1);
  return r;
}

template <class T>
Vec6<T> to_cont6d(const Quat<T>& q) {
  return to_cont6d(to_matrix(q));
}

// 6D -> rotation matrix by Gram-Schmidt, exactly HumanML3D's cont6d_to_matrix: the result is a rotation
// for any input whose two 3-vectors are non-zero and not parallel.
template <class T>
Mat3<T> cont6d_to_matrix(const Vec6<T>& d) {
  const Vec3<T> a1 = d.template head<3>(), a2 = d.template tail<3>();
  const Vec3<T> x = a1 / a1.norm();
  Vec3<T> z = x.cross(a2);
  z /= z.norm();
  const Vec3<T> y = z.cross(x);
  Mat3<T> m;
  m.col(0) = x;
  m.col(1) = y;
  m.col(2) = z;
  return m;
}

// Rotation by `angle` radians about `axis` (normalised here).
template <class T>
Quat<T> from_axis_angle(const Vec3<T>& axis, T angle) {
  const Vec3<T> u = axis.normalized() * std::sin(angle / T(2));
  return Quat<T>(std::cos(angle / T(2)), u.x(), u.y(), u.z());
}

// The rotation vector (axis * angle, angle in [0, pi]) of a unit quaternion.
template <class T>
Vec3<T> to_rotation_vector(const Quat<T>& q_in) {
  const Quat<T> q = q_in.w < T(0) ? Quat<T>(-q_in.w, -q_in.x, -q_in.y, -q_in.z) : q_in;
  const Vec3<T> u = q.vec();
  const T s = u.norm();
  if (s == T(0)) return Vec3<T>::Zero();
  const T angle = T(2) * std::atan2(s, q.w);
  return u * (angle / s);
}

template <class T>
Quat<T> from_rotation_vector(const Vec3<T>& v) {
  const T angle = v.norm();
  if (angle == T(0)) return Quat<T>::identity();
  return from_axis_angle<T>(v / angle, angle);
}

// Spherical interpolation along the shorter arc: slerp(a, b, 0) = a, slerp(a, b, 1) = +-b (same rotation).
template <class T>
Quat<T> slerp(const Quat<T>& a, Quat<T> b, T t) {
  T d = a.w * b.w + a.x * b.x + a.y * b.y + a.z * b.z;
  if (d < T(0)) {
    b = Quat<T>(-b.w, -b.x, -b.y, -b.z);
    d = -d;
  }
  T ka, kb;
  if (d > T(1) - T(16) * std::numeric_limits<T>::epsilon()) {  // nearly equal: the arc is a straight line
    ka = T(1) - t;
    kb = t;
  } else {
    const T theta = std::acos(d), s = std::sin(theta);
    ka = std::sin((T(1) - t) * theta) / s;
    kb = std::sin(t * theta) / s;
  }
  return normalized(Quat<T>(ka * a.w + kb * b.w, ka * a.x + kb * b.x, ka * a.y + kb * b.y, ka * a.z + kb * b.z));
}

}  // namespace fcm::motion
