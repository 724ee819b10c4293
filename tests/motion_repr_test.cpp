// The HumanML3D 263-d representation against the golden data of shared/golden/humanml3d (made by running
// the original HumanML3D code), the quaternion / 6D utilities, the Mean/Std normaliser (the one the data
// pipelines use: its load, feat_bias and in-place forms are tested here), and the gradient of
// the differentiable features -> joints map.
#include <fcm/io/npy.hpp>
#include <fcm/eval/metrics.hpp>
#include <fcm/motion/edit.hpp>
#include <fcm/motion/features.hpp>
#include <fcm/motion/foot_contact.hpp>
#include <fcm/motion/quaternion.hpp>
#include <fcm/motion/recover.hpp>
#include <fcm/motion/skeleton.hpp>
#include <fcm/motion/stitch.hpp>
#include <fcm/testing/gradcheck.hpp>

#include "support/paths.hpp"

#include <catch2/catch.hpp>

#include <array>
#include <cmath>
#include <filesystem>
#include <limits>
#include <numbers>
#include <set>
#include <string>
#include <vector>

#include <unistd.h>

namespace fm = fcm::motion;
using fcm::Index;
using fcm::Matrix;

namespace {

std::filesystem::path golden() { return fcm::test::golden_dir() / "humanml3d"; }

// An N-d golden array as [d0, d1*...*dk], checking the expected N-d shape.
Matrix<double> load_rows(const std::filesystem::path& path, const std::vector<Index>& want) {
  INFO("golden file " << path.string());
  const fcm::NpyArray<double> a = fcm::load_npy<double>(path);
  REQUIRE(a.shape == want);
  const Index rows = want.size() <= 1 ? 1 : want[0];  // a 1-d array is one row
  const Index cols = rows == 0 ? 0 : a.numel() / rows;
  Matrix<double> m(rows, cols);
  std::copy(a.data.begin(), a.data.end(), m.data());
  return m;
}

double max_abs_diff(const Matrix<double>& a, const Matrix<double>& b) {
  REQUIRE(a.rows() == b.rows());
  REQUIRE(a.cols() == b.cols());
  return a.size() == 0 ? 0.0 : (a - b).cwiseAbs().maxCoeff();
}

// Per block: continuous dims within atol, contacts identical.
void check_features(const std::string& clip, const Matrix<double>& got, const Matrix<double>& want, double atol) {
  REQUIRE(got.rows() == want.rows());
  REQUIRE(got.cols() == fm::kFeatureDim);
  REQUIRE(want.cols() == fm::kFeatureDim);
  for (const fm::FeatureBlock& blk : fm::kFeatureBlocks) {
    const double err = max_abs_diff(got.middleCols(blk.offset, blk.size), want.middleCols(blk.offset, blk.size));
    INFO(clip << " block " << blk.name << " [" << blk.offset << ", " << blk.offset + blk.size << ")");
    if (blk.offset == fm::kContactsOffset) CHECK(err == 0.0);
    else CHECK(err <= atol);
  }
}

const std::vector<std::pair<std::string, Index>> kClips = {
    {"dataset-2_walk-turn-left_normal_001", 68},
    {"dataset-2_wave-right-hand_normal_001", 125},
    {"dataset-1_run_normal_001", 16},
    {"dataset-1_walk-back_normal_001", 21},
};
const std::string kDebugClip = "dataset-2_walk-turn-left_normal_001";

Matrix<double> target_skeleton() { return load_rows(golden() / "target_skeleton.joints.npy", {22, 3}); }

fm::Quat<double> random_unit_quat(fcm::Rng& rng) {
  return fm::normalized(fm::Quat<double>(rng.normal(), rng.normal(), rng.normal(), rng.normal()));
}
fm::Vec3<double> random_vec(fcm::Rng& rng) { return fm::Vec3<double>(rng.normal(), rng.normal(), rng.normal()); }
double qdist(const fm::Quat<double>& a, const fm::Quat<double>& b) {
  return std::max({std::abs(a.w - b.w), std::abs(a.x - b.x), std::abs(a.y - b.y), std::abs(a.z - b.z)});
}

}  // namespace

// ---------------------------------------------------------------------------------------------------------
TEST_CASE("SMPL-22 skeleton data is self-consistent", "[motion]") {
  // Every chain link is a parent -> child edge, and every non-root joint is reached exactly once.
  std::set<int> reached;
  for (const auto& ch : fm::kKinematicChains)
    for (int k = 1; k < ch.size; ++k) {
      CHECK(fm::kParents[static_cast<size_t>(ch[k])] == ch[k - 1]);
      CHECK(reached.insert(ch[k]).second);
    }
  CHECK(reached.size() == 21);
  CHECK(fm::kParents[0] == -1);
  for (int j = 1; j < fm::kNumJoints; ++j) {
    const auto& r = fm::kRawOffsets[static_cast<size_t>(j)];
    CHECK(std::abs(r[0]) + std::abs(r[1]) + std::abs(r[2]) == 1.0);  // an axis unit vector
  }
  // Left joints along +X, right along -X (the character faces +Z).
  CHECK(fm::kRawOffsets[1][0] == 1.0);
  CHECK(fm::kRawOffsets[13][0] == 1.0);
  CHECK(fm::kRawOffsets[2][0] == -1.0);
  CHECK(fm::kRawOffsets[14][0] == -1.0);
  CHECK(std::string(fm::kJointNames[fm::kLegJoint1]) == "right_knee");
  CHECK(std::string(fm::kJointNames[fm::kLegJoint2]) == "right_ankle");
  CHECK(std::string(fm::kJointNames[fm::kFootLeft[1]]) == "left_foot");
  CHECK(fm::kFeatureBlocks.back().offset + fm::kFeatureBlocks.back().size == 263);
}

TEST_CASE("Quaternion identities", "[motion]") {
  fcm::Rng rng(7);
  for (int it = 0; it < 200; ++it) {
    const auto a = random_unit_quat(rng), b = random_unit_quat(rng);
    const auto v = random_vec(rng);
    INFO("iteration " << it);
    CHECK(qdist(a * fm::inverse(a), fm::Quat<double>::identity()) < 1e-14);
    CHECK(qdist(a * fm::conjugate(a), fm::Quat<double>::identity()) < 1e-14);
    // A non-unit quaternion's inverse is the true inverse.
    const fm::Quat<double> s(2 * a.w, 2 * a.x, 2 * a.y, 2 * a.z);
    CHECK(qdist(s * fm::inverse(s), fm::Quat<double>::identity()) < 1e-14);
    // Rotation preserves norms and agrees with the matrix; the product is the composition.
    CHECK(std::abs(fm::rotate(a, v).norm() - v.norm()) < 1e-13);
    CHECK((fm::rotate(a, v) - fm::to_matrix(a) * v).norm() < 1e-13);
    CHECK((fm::rotate(a * b, v) - fm::rotate(a, fm::rotate(b, v))).norm() < 1e-13);
    CHECK((fm::to_matrix(a * b) - fm::to_matrix(a) * fm::to_matrix(b)).norm() < 1e-13);
    CHECK((fm::rotate(fm::conjugate(a), fm::rotate(a, v)) - v).norm() < 1e-13);
    // Matrix round trip (sign-canonical w >= 0) and orthonormality.
    const fm::Mat3<double> m = fm::to_matrix(a);
    CHECK((m * m.transpose() - fm::Mat3<double>::Identity()).norm() < 1e-14);
    CHECK(std::abs(m.determinant() - 1.0) < 1e-14);
    const auto back = fm::from_matrix(m);
    CHECK(back.w >= 0);
    CHECK(std::min(qdist(back, a), qdist(back, fm::Quat<double>(-a.w, -a.x, -a.y, -a.z))) < 1e-13);
    // 6D: the first two columns, and Gram-Schmidt recovers the matrix, also from a scaled, sheared 6D.
    const fm::Vec6<double> d = fm::to_cont6d(a);
    CHECK(d(0) == m(0, 0));
    CHECK(d(1) == m(1, 0));
    CHECK(d(2) == m(2, 0));
    CHECK(d(3) == m(0, 1));
    CHECK(d(4) == m(1, 1));
    CHECK(d(5) == m(2, 1));
    CHECK((fm::cont6d_to_matrix(d) - m).norm() < 1e-14);
    fm::Vec6<double> skew = d;
    skew.head<3>() *= 3.0;
    skew.tail<3>() = 0.5 * skew.tail<3>() + 0.7 * d.head<3>();  // add some of column 0 to column 1
    CHECK((fm::cont6d_to_matrix(skew) - m).norm() < 1e-13);
    // between(a, b) maps the direction of a onto that of b, with w >= 0.
    const fm::Vec3<double> u = random_vec(rng), w = 2.5 * random_vec(rng);
    const auto q = fm::between(u, w);
    CHECK(q.w >= 0);
    CHECK(std::abs(q.norm() - 1) < 1e-14);
    CHECK((fm::rotate(q, u.normalized()) - w.normalized()).norm() < 1e-12);
    // Axis-angle round trip and slerp end points / midpoint.
    const auto rv = fm::to_rotation_vector(a);
    CHECK(rv.norm() <= std::numbers::pi + 1e-12);
    const auto a2 = fm::from_rotation_vector(rv);
    CHECK(std::min(qdist(a2, a), qdist(a2, fm::Quat<double>(-a.w, -a.x, -a.y, -a.z))) < 1e-12);
    const auto s0 = fm::slerp(a, b, 0.0), s1 = fm::slerp(a, b, 1.0), sh = fm::slerp(a, b, 0.5);
    CHECK(qdist(s0, a) < 1e-12);
    CHECK((fm::to_matrix(s1) - fm::to_matrix(b)).norm() < 1e-12);
    // The midpoint is the half rotation: applying it twice from a gives b.
    const auto half = fm::conjugate(a) * sh;
    CHECK((fm::to_matrix(a * half * half) - fm::to_matrix(b)).norm() < 1e-12);
  }
  // Known values: a quarter turn about +Y takes +Z to +X; between of parallel vectors is the identity;
  // between of opposite vectors is a half turn (NaN in the original, a valid rotation here).
  const auto qy = fm::from_axis_angle<double>({0, 1, 0}, std::numbers::pi / 2);
  CHECK((fm::rotate(qy, fm::Vec3<double>(0, 0, 1)) - fm::Vec3<double>(1, 0, 0)).norm() < 1e-15);
  CHECK(qdist(fm::between<double>({1, 2, 3}, {2, 4, 6}), fm::Quat<double>::identity()) < 1e-15);
  const auto flip = fm::between<double>({0, 0, -1}, {0, 0, 1});
  CHECK((fm::rotate(flip, fm::Vec3<double>(0, 0, -1)) - fm::Vec3<double>(0, 0, 1)).norm() < 1e-15);
  CHECK(std::isnan(fm::between<double>({0, 0, 0}, {0, 0, 1}).w));
}

TEST_CASE("The Gaussian filter is scipy's gaussian_filter1d(sigma, mode='nearest')", "[motion]") {
  // A constant stays constant (weights sum to 1, edges replicated), also for T shorter than the kernel.
  const Matrix<double> c = Matrix<double>::Constant(5, 3, 2.5);
  CHECK((fm::gaussian_filter_nearest(c, 20.0) - c).cwiseAbs().maxCoeff() < 1e-14);
  // A unit impulse in a long signal gives the normalised kernel; radius int(4 * 2 + 0.5) = 8.
  Matrix<double> x = Matrix<double>::Zero(41, 1);
  x(20, 0) = 1;
  const Matrix<double> y = fm::gaussian_filter_nearest(x, 2.0);
  double sum = 0;
  for (int k = -8; k <= 8; ++k) sum += std::exp(-k * k / 8.0);
  for (int k = -10; k <= 10; ++k) {
    INFO("offset " << k);
    CHECK(y(20 + k, 0) == Approx(std::abs(k) <= 8 ? std::exp(-k * k / 8.0) / sum : 0.0).margin(1e-16));
  }
}

// ---------------------------------------------------------------------------------------------------------
TEST_CASE("joints_to_features reproduces HumanML3D's process_file on every golden clip", "[motion][golden]") {
  const Matrix<double> target = target_skeleton();
  for (const auto& [clip, frames] : kClips) {
    INFO("clip " << clip);
    const Matrix<double> joints = load_rows(golden() / (clip + ".joints.npy"), {frames, 22, 3});
    const Matrix<double> want = load_rows(golden() / (clip + ".features.npy"), {frames - 1, 263});
    const fm::MotionFeatures got = fm::process_motion(joints, target);
    check_features(clip, got.features, want, 1e-4);
    CHECK(got.scale == Approx(1.0).margin(1e-6));  // same rig as the target: README "Extra case"
    // The templated float entry point gives the same features (float output rounding only).
    const Matrix<float> f = fm::joints_to_features<float>(joints.cast<float>(), target.cast<float>());
    CHECK(max_abs_diff(f.cast<double>(), want) <= 1e-4);

    // recover_from_ric of our features reproduces the golden recovered joints, and our own G exactly.
    const Matrix<double> rec_want = load_rows(golden() / (clip + ".recovered_joints.npy"), {frames - 1, 22, 3});
    const Matrix<double> rec = fm::recover_from_ric(got.features);
    CHECK(max_abs_diff(rec, rec_want) <= 1e-4);
    CHECK(max_abs_diff(rec, got.global_positions.topRows(frames - 1)) <= 1e-12);
    // And the golden features recover the golden joints (double arithmetic vs the original's float32).
    CHECK(max_abs_diff(fm::recover_from_ric(want), rec_want) <= 1e-5);
  }
}

TEST_CASE("Every intermediate stage matches the golden debug arrays", "[motion][golden]") {
  const std::string p = kDebugClip + ".debug_";
  const Index n = 68;
  const Matrix<double> joints = load_rows(golden() / (kDebugClip + ".joints.npy"), {n, 22, 3});
  const fm::MotionFeatures got = fm::process_motion(joints, target_skeleton());
  auto check = [&](const std::string& name, const Matrix<double>& mine, const std::vector<Index>& shape,
                   double tol = 1e-4) {
    const Matrix<double> want = load_rows(golden() / (p + name + ".npy"), shape);
    INFO("debug array " << name);
    CHECK(max_abs_diff(mine, want) <= tol);
  };
  check("uniform_src_offsets", got.uniform_src_offsets, {22, 3});
  check("uniform_quat_params", got.uniform_quat_params, {n, 22, 4});
  check("uniform_positions", got.uniform_positions, {n, 22, 3});
  check("floor_centred_positions", got.floor_centred_positions, {n, 22, 3});
  check("forward_init", got.forward_init.transpose(), {3});
  const fm::Quat<double> qi = got.root_quat_init;
  check("root_quat_init", (Matrix<double>(1, 4) << qi.w, qi.x, qi.y, qi.z).finished(), {4});
  check("global_positions", got.global_positions, {n, 22, 3});
  check("forward_raw", got.forward_raw, {n, 3});
  check("forward_smoothed_unnormalised", got.forward_smoothed_unnormalised, {n, 3});
  // The filter itself, on the original's own unsmoothed input: scipy's gaussian_filter1d to rounding.
  check("forward_smoothed_unnormalised",
        fm::gaussian_filter_nearest(load_rows(golden() / (p + "forward_raw.npy"), {n, 3}), 20.0), {n, 3}, 1e-14);
  check("quat_params", got.quat_params, {n, 22, 4});
  check("r_rot", got.r_rot, {n, 4});
  check("cont6d_params", got.cont6d_params, {n, 22, 6});
  check("ric_positions", got.ric_positions, {n, 22, 3});
  // r_rot[0] is forced to the identity; the target is this clip's frame 0, so the source offsets equal the
  // target's.
  CHECK(got.r_rot.row(0) == (Matrix<double>(1, 4) << 1, 0, 0, 0).finished());
  CHECK(max_abs_diff(got.uniform_src_offsets, load_rows(golden() / "target_skeleton.offsets.npy", {22, 3})) <= 1e-6);
  CHECK(max_abs_diff(fm::skeleton_offsets(target_skeleton()), load_rows(golden() / "target_skeleton.offsets.npy", {22, 3})) <= 1e-6);
}

TEST_CASE("A target skeleton of other proportions is imposed as the original does (extra case)", "[motion][golden]") {
  const auto dir = golden() / "extra";
  const std::string clip = "dataset-1_run_normal_001.target_yscaled";
  const Matrix<double> target = load_rows(dir / "target_skeleton_yscaled.joints.npy", {22, 3});
  CHECK(max_abs_diff(fm::skeleton_offsets(target), load_rows(dir / "target_skeleton_yscaled.offsets.npy", {22, 3})) <= 1e-6);
  const Matrix<double> joints = load_rows(dir / (clip + ".joints.npy"), {16, 22, 3});
  const fm::MotionFeatures got = fm::process_motion(joints, target);
  CHECK(got.scale == Approx(1.0691).margin(1e-4));
  check_features(clip, got.features, load_rows(dir / (clip + ".features.npy"), {15, 263}), 1e-4);
  const Matrix<double> rec_want = load_rows(dir / (clip + ".recovered_joints.npy"), {15, 22, 3});
  CHECK(max_abs_diff(fm::recover_from_ric(got.features), rec_want) <= 1e-4);
  // The imposed bone lengths are the target's, on every frame.
  const Matrix<double> off = fm::skeleton_offsets(target);
  for (Index t = 0; t < got.uniform_positions.rows(); ++t)
    for (int j = 1; j < fm::kNumJoints; ++j) {
      const int par = fm::kParents[static_cast<size_t>(j)];
      const double len = (got.uniform_positions.row(t).segment(3 * j, 3) - got.uniform_positions.row(t).segment(3 * par, 3)).norm();
      CHECK(len == Approx(off.row(j).norm()).margin(1e-12));
    }
}

TEST_CASE("Features do not depend on where the clip starts or which way it faces", "[motion]") {
  // Steps B-D put every clip on the floor at the origin facing +Z, so a global yaw, an XZ shift and a
  // vertical shift of the input change nothing.
  const std::string clip = "dataset-1_run_normal_001";
  const Matrix<double> joints = load_rows(golden() / (clip + ".joints.npy"), {16, 22, 3});
  const Matrix<double> target = target_skeleton();
  const auto q = fm::from_axis_angle<double>({0, 1, 0}, 2.1);
  Matrix<double> moved(joints.rows(), joints.cols());
  for (Index t = 0; t < joints.rows(); ++t)
    for (int j = 0; j < fm::kNumJoints; ++j)
      moved.row(t).segment(3 * j, 3) =
          (fm::rotate(q, fm::Vec3<double>(joints.row(t).segment(3 * j, 3).transpose())) + fm::Vec3<double>(3.0, 0.4, -1.5)).transpose();
  const Matrix<double> a = fm::joints_to_features(joints, target), b = fm::joints_to_features(moved, target);
  CHECK(max_abs_diff(a.leftCols(fm::kContactsOffset), b.leftCols(fm::kContactsOffset)) < 1e-10);
  CHECK(a.rightCols(4) == b.rightCols(4));
}

TEST_CASE("continue_after keeps the given frames and undoes where the generated motion stands and faces", "[motion][control]") {
  // A real walk-and-turn; "generated" = the same motion turned by 1.1 rad, moved in x and z and put on the
  // floor of its first P frames at y = 0, as recover_from_ric places a model's motion: joined at frame P - 1
  // it must be the original again, with nothing left to blend.
  const Matrix<double> joints = load_rows(golden() / "dataset-2_walk-turn-left_normal_001.joints.npy", {68, 22, 3});
  const Index P = 30;
  const double floor = fm::floor_height(joints.topRows(P));
  const auto q = fm::from_axis_angle<double>({0, 1, 0}, 1.1);
  Matrix<double> generated(joints.rows(), joints.cols());
  for (Index t = 0; t < joints.rows(); ++t)
    for (int j = 0; j < fm::kNumJoints; ++j)
      generated.row(t).segment(3 * j, 3) =
          (fm::rotate(q, fm::Vec3<double>(joints.row(t).segment(3 * j, 3).transpose())) + fm::Vec3<double>(2.0, -floor, -0.7))
              .transpose();
  CHECK(fm::facing_yaw(generated, 10) - fm::facing_yaw(joints, 10) == Approx(1.1).margin(1e-9));
  const Matrix<double> given = joints.topRows(P);
  const Matrix<double> out = fm::continue_after(given, generated, 8);
  REQUIRE(out.rows() == joints.rows());
  CHECK(out.topRows(P) == given);  // bit for bit
  CHECK(max_abs_diff(out, joints) < 1e-9);

  // A pose that differs at the seam: the difference is added at the frames after it, fading out with a
  // raised cosine over blend_frames frames, and the frames past the blend are the rigidly moved ones.
  Matrix<double> off = generated;
  off.rightCols(63).array() += 0.05;  // every joint but the root, 5 cm in x, y and z
  const Matrix<double> rigid = fm::continue_after(given, generated, 0);
  const Matrix<double> blended = fm::continue_after(given, off, 8);
  const Matrix<double> moved = fm::continue_after(given, off, 0);
  const Matrix<double> d = moved.row(P) - rigid.row(P);  // the 5 cm as placed: the same at every frame
  CHECK(d.cwiseAbs().maxCoeff() > 0.01);
  for (Index t = P; t < joints.rows(); ++t) {
    const Index after = t - (P - 1);
    const double w = after >= 8 ? 0.0 : 0.5 * (1 + std::cos(std::numbers::pi * static_cast<double>(after) / 8));
    INFO("frame " << t);
    CHECK(max_abs_diff(blended.row(t), moved.row(t) - w * d) < 1e-9);
  }
  // Past the blend the offset is the generated motion's own (moved rigidly like the rest).
  CHECK(max_abs_diff(blended.bottomRows(10), moved.bottomRows(10)) < 1e-12);
  CHECK(max_abs_diff(rigid.bottomRows(10), joints.bottomRows(10)) < 1e-9);
  // The seam is continuous: the jump in velocity at the first new frame is no larger than the clip's own
  // largest frame-to-frame change of velocity, plus the share of the 5 cm the cosine lets through at its
  // first frame, (1 - cos(pi / 8)) / 2 of it.
  double clip_accel = 0;
  for (Index t = 1; t + 1 < joints.rows(); ++t)
    clip_accel = std::max(clip_accel, max_abs_diff(joints.row(t + 1) - joints.row(t), joints.row(t) - joints.row(t - 1)));
  const double seam_accel = max_abs_diff(blended.row(P) - blended.row(P - 1), blended.row(P - 1) - blended.row(P - 2));
  CHECK(seam_accel <= clip_accel + 0.05 * 0.5 * (1 - std::cos(std::numbers::pi / 8)) + 1e-9);

  CHECK_THROWS_WITH(fm::continue_after(Matrix<double>::Zero(3, 65), generated), Catch::Contains("joints must be [T, 66]"));
  CHECK_THROWS_WITH(fm::continue_after(joints, given), Catch::Contains("needs 1 <= given frames <= generated frames, got 68 and 30"));
}

namespace {

// A real walk as the model hands one over: golden features -> recover_from_ric (the floor at y = 0), and its
// contact channels. Legs: hip, knee, ankle, toe.
struct RealWalk {
  Matrix<double> features, joints, contacts;
};
RealWalk real_walk() {
  RealWalk w;
  w.features = load_rows(golden() / (kDebugClip + ".features.npy"), {67, 263});
  w.joints = fm::recover_from_ric(w.features);
  w.contacts = fm::contact_channels(w.features);
  return w;
}
constexpr std::array<std::array<int, 4>, 2> kLegChains = {{{1, 4, 7, 10}, {2, 5, 8, 11}}};

Eigen::Vector3d at(const Matrix<double>& j, Index t, int k) { return j.block(t, 3 * k, 1, 3).transpose(); }

// Frames of foot `leg` (0 left, 1 right) that the clean-up plants: channel > 0.5 and toe below 8 cm, gaps of
// at most two frames filled.
std::vector<bool> planted_frames(const Matrix<double>& j, const Matrix<double>& c, int leg) {
  std::vector<bool> on(static_cast<size_t>(j.rows()));
  for (Index t = 0; t < j.rows(); ++t) on[static_cast<size_t>(t)] = c(t, 2 * leg + 1) > 0.5 && j(t, 3 * kLegChains[leg][3] + 1) < 0.08;
  // gaps of one or two frames are filled
  for (Index t = 1; t + 1 < j.rows(); ++t) {
    if (on[static_cast<size_t>(t)] || !on[static_cast<size_t>(t - 1)]) continue;
    Index e = t;
    while (e < j.rows() && !on[static_cast<size_t>(e)]) ++e;
    if (e < j.rows() && e - t <= 2)
      for (Index u = t; u < e; ++u) on[static_cast<size_t>(u)] = true;
  }
  return on;
}

// Whether leg `leg` of frame t of `j` reaches the ankle position that puts its toe at `lock`.
bool reaches(const Matrix<double>& j, Index t, int leg, const Eigen::Vector3d& lock) {
  const auto [hip, knee, ankle, toe] = kLegChains[static_cast<size_t>(leg)];
  const Eigen::Vector3d target = at(j, t, ankle) + (lock - at(j, t, toe));
  return (target - at(j, t, hip)).norm() < (at(j, t, knee) - at(j, t, hip)).norm() + (at(j, t, ankle) - at(j, t, knee)).norm() - 1e-6;
}

}  // namespace

TEST_CASE("lock_feet holds every planted toe still on the floor, moves only knees, ankles and toes, keeps bone lengths",
          "[motion][control][feet]") {
  // The real walk with its whole body swaying 4 cm sideways (period 6.3 frames, up to 4 cm per frame):
  // planted toes slide.
  const RealWalk w = real_walk();
  Matrix<double> sway = w.joints;
  for (Index t = 0; t < sway.rows(); ++t)
    for (int k = 0; k < fm::kNumJoints; ++k) sway(t, 3 * k) += 0.04 * std::sin(static_cast<double>(t));
  fm::FootCleanupOptions opt;
  opt.swing_clearance = 0;  // locking alone here
  const Matrix<double> out = fm::lock_feet(sway, w.contacts, 0.0, opt);
  REQUIRE(out.rows() == sway.rows());

  std::set<int> legs;
  for (const auto& chain : kLegChains) legs.insert({chain[1], chain[2], chain[3]});
  for (int k = 0; k < fm::kNumJoints; ++k)
    if (!legs.count(k)) CHECK(out.middleCols(3 * k, 3) == sway.middleCols(3 * k, 3));  // bit for bit
  Index reached = 0, straight = 0;
  for (int leg = 0; leg < 2; ++leg) {
    const auto [hip, knee, ankle, toe] = kLegChains[static_cast<size_t>(leg)];
    for (Index t = 0; t < out.rows(); ++t) {
      CHECK(std::abs((at(out, t, knee) - at(out, t, hip)).norm() - (at(sway, t, knee) - at(sway, t, hip)).norm()) < 1e-9);
      CHECK(std::abs((at(out, t, ankle) - at(out, t, knee)).norm() - (at(sway, t, ankle) - at(sway, t, knee)).norm()) < 1e-9);
      CHECK((at(out, t, toe) - at(out, t, ankle) - (at(sway, t, toe) - at(sway, t, ankle))).norm() < 1e-12);
    }
    // Every planting: the toe at its mean position, on the floor, where the leg reaches it;
    // where it does not, the leg is straight and the toe nearer to it than it was.
    const std::vector<bool> on = planted_frames(sway, w.contacts, leg);
    for (Index a = 0; a < out.rows(); ++a) {
      if (!on[static_cast<size_t>(a)] || (a > 0 && on[static_cast<size_t>(a - 1)])) continue;
      Index b = a;
      while (b + 1 < out.rows() && on[static_cast<size_t>(b + 1)]) ++b;
      Eigen::Vector3d lock = Eigen::Vector3d::Zero();  // the planting's mean position, on the floor
      for (Index t = a; t <= b; ++t) lock += at(sway, t, toe);
      lock /= static_cast<double>(b - a + 1);
      lock.y() = 0;
      for (Index t = a; t <= b; ++t) {
        INFO("leg " << leg << " frame " << t);
        const double leg_length = (at(sway, t, knee) - at(sway, t, hip)).norm() + (at(sway, t, ankle) - at(sway, t, knee)).norm();
        if (reaches(sway, t, leg, lock)) {
          CHECK((at(out, t, toe) - lock).norm() < 1e-9);
          ++reached;
        } else {
          CHECK((at(out, t, ankle) - at(out, t, hip)).norm() > leg_length - 1e-6);
          CHECK((at(out, t, toe) - lock).norm() < (at(sway, t, toe) - lock).norm());
          ++straight;
        }
      }
    }
  }
  // Both feet, much of the clip: the checks above are not empty. (Walking stands on a nearly straight leg,
  // so a 4 cm sway of the hips puts some frames at a planting's ends out of its reach: 11 of 81 here.)
  INFO("planted frames reached " << reached << ", out of reach " << straight);
  CHECK(reached >= 40);
  // The measure (eval/metrics.hpp): the sway makes the real walk skate; locked, it skates no more than the walk.
  const double real = fcm::eval::foot_skating_ratio(w.joints), swaying = fcm::eval::foot_skating_ratio(sway),
               locked = fcm::eval::foot_skating_ratio(out);
  INFO("skating: real " << real << ", swaying " << swaying << ", locked " << locked);
  CHECK(swaying > real + 0.2);
  CHECK(locked < swaying - 0.2);
  // Nothing planted: nothing moves.
  CHECK(fm::lock_feet(sway, Matrix<double>::Zero(sway.rows(), 4), 0.0, opt) == sway);
}

TEST_CASE("lock_feet keeps the rows before first_free and holds a planting that runs across them", "[motion][control][feet]") {
  const RealWalk w = real_walk();
  Matrix<double> sway = w.joints;
  for (Index t = 0; t < sway.rows(); ++t)
    for (int k = 0; k < fm::kNumJoints; ++k) sway(t, 3 * k + 2) += 0.04 * std::sin(static_cast<double>(t));
  for (Index first_free : {Index(10), Index(25), Index(40)}) {
    INFO("first_free " << first_free);
    const Matrix<double> out = fm::lock_feet(sway, w.contacts, 0.0, {}, first_free);
    CHECK(out.topRows(first_free) == sway.topRows(first_free));
    Index across = 0;
    for (int leg = 0; leg < 2; ++leg) {
      const int toe = kLegChains[static_cast<size_t>(leg)][3];
      const std::vector<bool> on = planted_frames(sway, w.contacts, leg);
      if (!on[static_cast<size_t>(first_free - 1)]) continue;
      // Held where the kept frame has the toe: exactly from blend_frames (6) after it, nearer before that.
      const Eigen::Vector3d kept = at(sway, first_free - 1, toe);
      for (Index t = first_free; t < out.rows() && on[static_cast<size_t>(t)]; ++t, ++across)
        if (t >= first_free - 1 + 6 && reaches(sway, t, leg, kept))
          CHECK((at(out, t, toe) - kept).norm() < 1e-9);
        else
          CHECK((at(out, t, toe) - kept).norm() <= (at(sway, t, toe) - kept).norm() + 1e-12);
    }
    if (first_free == 25) CHECK(across > 0);  // a planting runs across frame 24 of this walk
  }
  CHECK_THROWS_WITH(fm::lock_feet(sway, w.contacts, 0.0, {}, sway.rows() + 1), Catch::Contains("first_free 68 outside [0, 67]"));
}

TEST_CASE("swing clearance lifts a shuffling step to the clearance and leaves high steps alone", "[motion][control][feet]") {
  const RealWalk w = real_walk();
  // Shuffle: every toe and ankle no higher than 3 cm (the legs' lengths change: this is only the input).
  Matrix<double> shuffle = w.joints;
  for (Index t = 0; t < shuffle.rows(); ++t)
    for (int k : {7, 8, 10, 11}) shuffle(t, 3 * k + 1) = std::min(shuffle(t, 3 * k + 1), 0.03);
  fm::FootCleanupOptions opt;
  opt.swing_clearance = 0.09;
  const Matrix<double> out = fm::lock_feet(shuffle, w.contacts, 0.0, opt);
  opt.swing_clearance = 0;
  const Matrix<double> no_lift = fm::lock_feet(shuffle, w.contacts, 0.0, opt);
  Index steps = 0;
  for (int leg = 0; leg < 2; ++leg) {
    const int toe = kLegChains[static_cast<size_t>(leg)][3];
    const std::vector<bool> on = planted_frames(shuffle, w.contacts, leg);
    for (Index b = 0; b + 1 < out.rows(); ++b) {
      if (!on[static_cast<size_t>(b)] || on[static_cast<size_t>(b + 1)]) continue;  // b: a planting's last frame
      Index a = b + 1;
      while (a < out.rows() && !on[static_cast<size_t>(a)]) ++a;
      if (a == out.rows() || a - b < 2) continue;
      double peak = -1, unlifted = -1;
      for (Index t = b + 1; t < a; ++t) {
        peak = std::max(peak, out(t, 3 * toe + 1));
        unlifted = std::max(unlifted, no_lift(t, 3 * toe + 1));
      }
      INFO("leg " << leg << " swing " << b << ".." << a);
      CHECK(unlifted < 0.05);  // without the lift the step shuffles...
      CHECK(peak > 0.09 - 1e-9);  // ...with it, it clears the floor by 9 cm
      ++steps;
    }
  }
  CHECK(steps >= 2);
}

TEST_CASE("optional smoothing lowers the jerk of the cleaned motion and leaves kept frames alone", "[motion][control][feet]") {
  const RealWalk w = real_walk();
  Matrix<double> sway = w.joints;
  for (Index t = 0; t < sway.rows(); ++t)
    for (int k = 0; k < fm::kNumJoints; ++k) sway(t, 3 * k) += 0.04 * std::sin(static_cast<double>(t));
  fm::FootCleanupOptions opt;
  const Matrix<double> locked = fm::lock_feet(sway, w.contacts, 0.0, opt, 20);
  opt.smooth_sigma = 1.5;
  const Matrix<double> smoothed = fm::lock_feet(sway, w.contacts, 0.0, opt, 20);
  CHECK(smoothed.topRows(20) == sway.topRows(20));  // kept, bit for bit
  INFO("jerk: locked " << fcm::eval::mean_jerk(locked) << ", smoothed " << fcm::eval::mean_jerk(smoothed));
  CHECK(fcm::eval::mean_jerk(smoothed.bottomRows(47)) < 0.7 * fcm::eval::mean_jerk(locked.bottomRows(47)));
  opt.smooth_sigma = -1;
  CHECK_THROWS_WITH(fm::lock_feet(sway, w.contacts, 0.0, opt), Catch::Contains("smooth_sigma >= 0"));
}

TEST_CASE("clean_feet stands planted toes on the floor, and the options and shapes are checked", "[motion][control][feet]") {
  const RealWalk w = real_walk();
  fm::FootCleanupOptions all_planted;
  all_planted.contact_height = 1.0;
  const double own = fm::align_floor_shift(w.joints, w.contacts, 0.0, all_planted);
  CHECK(std::abs(own) < 0.01);  // a real walk's planted toes are on its floor already
  Matrix<double> raised = w.joints;
  for (int k = 0; k < fm::kNumJoints; ++k) raised.col(3 * k + 1).array() += 0.03;
  fm::FootCleanupOptions opt;
  opt.swing_clearance = 0;
  opt.contact_height = 1.0;  // the same toes planted at either height
  CHECK(std::abs(fm::align_floor_shift(raised, w.contacts, 0.0, opt) - (own + 0.03)) < 1e-12);
  const Matrix<double> cleaned = fm::clean_feet(raised, w.contacts, 0.0, opt);
  // Standing on the floor again: the pelvis where the real walk has it, less its own small offset.
  CHECK(max_abs_diff(cleaned.col(1), (w.joints.col(1).array() - own).matrix()) < 1e-12);

  CHECK_THROWS_WITH(fm::contact_channels(Matrix<double>::Zero(5, 262)), Catch::Contains("[T, 263] or contacts [T, 4], got [5, 262]"));
  CHECK_THROWS_WITH(fm::lock_feet(w.joints, w.contacts.topRows(5), 0.0), Catch::Contains("contacts must be [T, 4] for joints of 67 frames"));
  opt.contact_height = 0;
  CHECK_THROWS_WITH(fm::clean_feet(w.joints, w.contacts, 0.0, opt), Catch::Contains("contact_height > 0"));
}

TEST_CASE("reach_keyframes gives the keys bit for bit and undoes where the generated motion stands and faces",
          "[motion][control][inbetween]") {
  // Keys from a real walk-and-turn; "generated" = the same walk turned by -0.8 rad, moved and on y = 0: the
  // result must be the walk again everywhere, the key rows bit for bit.
  const Matrix<double> walk = load_rows(golden() / "dataset-2_walk-turn-left_normal_001.joints.npy", {68, 22, 3});
  const double floor = fm::floor_height(walk);
  const auto q = fm::from_axis_angle<double>({0, 1, 0}, -0.8);
  Matrix<double> generated(walk.rows(), walk.cols());
  for (Index t = 0; t < walk.rows(); ++t)
    for (int j = 0; j < fm::kNumJoints; ++j) {
      const fm::Vec3<double> p = fm::rotate(q, fm::Vec3<double>(walk(t, 3 * j), walk(t, 3 * j + 1), walk(t, 3 * j + 2)));
      generated.block(t, 3 * j, 1, 3) << p.x() + 2.5, p.y() - floor, p.z() - 1.0;
    }
  const std::vector<fm::KeySpan> keys = {{5, walk.middleRows(5, 1)}, {30, walk.middleRows(30, 6)}, {67, walk.middleRows(67, 1)}};
  const Matrix<double> out = fm::reach_keyframes(generated, keys, 8, floor);
  CHECK(max_abs_diff(out, walk) < 1e-9);
  for (const fm::KeySpan& k : keys) CHECK(out.middleRows(k.frame, k.joints.rows()) == k.joints);

  // Keys the motion does not pass through: a pose 1 m to the side, turned by 90 degrees, at frame 40.
  Matrix<double> moved = walk.middleRows(40, 1);
  const auto quarter = fm::from_axis_angle<double>({0, 1, 0}, std::numbers::pi / 2);
  for (int j = 0; j < fm::kNumJoints; ++j) {
    const fm::Vec3<double> p = fm::rotate(quarter, fm::Vec3<double>(moved(0, 3 * j) - walk(40, 0), moved(0, 3 * j + 1), moved(0, 3 * j + 2) - walk(40, 2)));
    moved.block(0, 3 * j, 1, 3) << p.x() + walk(40, 0) + 1.0, p.y(), p.z() + walk(40, 2);
  }
  const std::vector<fm::KeySpan> far = {{5, walk.middleRows(5, 1)}, {40, moved}};
  const Matrix<double> bent = fm::reach_keyframes(generated, far, 8, floor);
  CHECK(bent.row(40) == moved.row(0));
  CHECK(std::abs(std::remainder(fm::facing_yaw(bent, 40) - fm::facing_yaw(moved, 0), 2 * std::numbers::pi)) < 1e-9);
  // the path bends towards the key: the root's steps change smoothly (no step 3x the walk's largest)
  double walk_step = 0, bent_step = 0;
  for (Index t = 1; t < walk.rows(); ++t) {
    walk_step = std::max(walk_step, (walk.row(t) - walk.row(t - 1)).cwiseAbs().maxCoeff());
    bent_step = std::max(bent_step, (bent.row(t) - bent.row(t - 1)).cwiseAbs().maxCoeff());
  }
  INFO("largest step: walk " << walk_step << ", in-between " << bent_step);
  CHECK(bent_step < 3 * walk_step);

  CHECK_THROWS_WITH(fm::reach_keyframes(generated, {{60, walk.topRows(9)}}), Catch::Contains("does not fit in the motion's 68 frames"));
  CHECK_THROWS_WITH(fm::reach_keyframes(generated, {{10, walk.topRows(5)}, {12, walk.topRows(1)}}),
                    Catch::Contains("keyframe 1 (at frame 12) overlaps keyframe 0 (which covers [10, 15)"));
  CHECK_THROWS_WITH(fm::reach_keyframes(generated, {{10, walk.leftCols(63)}}), Catch::Contains("must be joints [n >= 1, 66]"));
}

TEST_CASE("transfer_joints edits only the chosen joints over the chosen frames, with the clip's bone lengths",
          "[motion][control][edit]") {
  // The user's clip: a real walk-and-turn. The "generated" one: a real right-hand wave, turned by 1 rad and
  // moved: over frames [20, 50] the upper body is to take the wave's bone directions in the walk's facing.
  const Matrix<double> walk = load_rows(golden() / "dataset-2_walk-turn-left_normal_001.joints.npy", {68, 22, 3});
  const Matrix<double> wave_clip = load_rows(golden() / "dataset-2_wave-right-hand_normal_001.joints.npy", {125, 22, 3});
  const auto q = fm::from_axis_angle<double>({0, 1, 0}, 1.0);
  Matrix<double> wave(68, 66);
  for (Index t = 0; t < 68; ++t)
    for (int j = 0; j < fm::kNumJoints; ++j)
      wave.block(t, 3 * j, 1, 3) =
          (fm::rotate(q, fm::Vec3<double>(wave_clip.row(t + 40).segment(3 * j, 3).transpose())) + fm::Vec3<double>(3.0, 0.1, -2.0)).transpose();
  const fm::JointMask upper = fm::parse_joint_set("upper");
  const Matrix<double> out = fm::transfer_joints(walk, wave, 20, 50, upper, 6);
  CHECK(out.topRows(20) == walk.topRows(20));  // bit for bit
  CHECK(out.bottomRows(17) == walk.bottomRows(17));
  for (int j : {0, 1, 2, 4, 5, 7, 8, 10, 11}) CHECK(out.middleCols(3 * j, 3) == walk.middleCols(3 * j, 3));  // the lower body
  for (Index t = 20; t <= 50; ++t)
    for (int j = 1; j < fm::kNumJoints; ++j) {
      const int p = fm::kParents[static_cast<size_t>(j)];
      const Eigen::Vector3d bone = at(out, t, j) - at(out, t, p), own = at(walk, t, j) - at(walk, t, p);
      CHECK(std::abs(bone.norm() - own.norm()) < 1e-9);
      if (t >= 27 && t <= 43 && upper[static_cast<size_t>(j)]) {  // past the 6-frame ramps: the wave's direction
        const double yaw = fm::facing_yaw(walk, t) - fm::facing_yaw(wave, t);
        const Eigen::Vector3d g = at(wave, t, j) - at(wave, t, p);
        const Eigen::Vector3d turned(std::cos(yaw) * g.x() + std::sin(yaw) * g.z(), g.y(), -std::sin(yaw) * g.x() + std::cos(yaw) * g.z());
        CHECK((bone.normalized() - turned.normalized()).norm() < 1e-9);
      }
    }
  // The right wrist is raised by the edit (the wave), the left one is not much.
  CHECK(out(35, 3 * 21 + 1) > walk(35, 3 * 21 + 1) + 0.2);

  const fm::JointMask some = fm::parse_joint_set("left_arm, head,5");
  for (int j = 0; j < fm::kNumJoints; ++j) CHECK(some[static_cast<size_t>(j)] == (j == 13 || j == 16 || j == 18 || j == 20 || j == 12 || j == 15 || j == 5));
  const fm::JointMask lower = fm::parse_joint_set("lower");
  CHECK(std::count(lower.begin(), lower.end(), true) == 8);
  CHECK_THROWS_WITH(fm::parse_joint_set("upper,lefthand"), Catch::Contains("unknown joint or set 'lefthand'") && Catch::Contains("left_elbow"));
  CHECK_THROWS_WITH(fm::parse_joint_set("pelvis"), Catch::Contains("the pelvis cannot be edited"));
  CHECK_THROWS_WITH(fm::parse_joint_set("0"), Catch::Contains("outside 1-21"));
  CHECK_THROWS_WITH(fm::parse_joint_set(" , "), Catch::Contains("names no joint"));
  CHECK_THROWS_WITH(fm::transfer_joints(walk, wave, 60, 70, upper), Catch::Contains("is not inside the motion's frames [0, 67]"));
}

TEST_CASE("joints_to_features and recover_from_ric reject bad input with a clear message", "[motion]") {
  const Matrix<double> target = Matrix<double>::Random(22, 3);
  CHECK_THROWS_AS(fm::joints_to_features<double>(Matrix<double>::Zero(5, 65), target), fcm::ShapeError);
  CHECK_THROWS_WITH(fm::joints_to_features<double>(Matrix<double>::Random(1, 66), target),
                    Catch::Contains("joints must be [T, 66]") && Catch::Contains("T >= 2"));
  CHECK_THROWS_WITH(fm::joints_to_features<double>(Matrix<double>::Random(4, 66), Matrix<double>::Random(21, 3)),
                    Catch::Contains("target_skeleton") && Catch::Contains("[22, 3]"));
  Matrix<double> bad = Matrix<double>::Random(4, 66);
  bad(2, 7) = std::nan("");
  CHECK_THROWS_WITH(fm::joints_to_features<double>(bad, target), Catch::Contains("[2, 7]") && Catch::Contains("not finite"));
  // All joints at one point: every bone has zero length, the procedure is undefined.
  CHECK_THROWS_WITH(fm::joints_to_features<double>(Matrix<double>::Ones(4, 66), target), Catch::Contains("not finite"));
  CHECK_THROWS_AS(fm::recover_from_ric<double>(Matrix<double>::Zero(3, 262)), fcm::ShapeError);
}

// ---------------------------------------------------------------------------------------------------------
TEST_CASE("Normalizer round-trips with HumanML3D's Mean/Std and names the file on bad statistics", "[motion]") {
  const auto dir = fcm::test::data_dir() / "humanml3d";
  const fm::Normalizer norm = fm::Normalizer::load(dir / "Mean.npy", dir / "Std.npy");
  REQUIRE(norm.dim() == 263);
  CHECK(norm.stddev().minCoeff() > 0.0);
  const Matrix<double> x = load_rows(golden() / (kDebugClip + ".features.npy"), {67, 263});
  const Matrix<double> z = norm.normalized(x);
  CHECK(max_abs_diff(norm.denormalized(z), x) < 1e-12);
  CHECK((z(3, 10) * norm.stddev()(10) + norm.mean()(10)) == Approx(x(3, 10)).epsilon(1e-14));
  // Float: the same map at float rounding, both directions; the in-place forms give the copying forms'
  // numbers exactly, on a whole matrix and on a block of one.
  const Matrix<float> xf = x.cast<float>();
  const Matrix<float> zf = norm.normalized(xf);
  CHECK(max_abs_diff(zf.cast<double>(), z) < 1e-4);
  CHECK(std::abs(zf(2, 7) - (xf(2, 7) - norm.mean()(7)) / norm.stddev()(7)) < 1e-5);
  CHECK(max_abs_diff(norm.denormalized(zf).cast<double>(), xf.cast<double>()) < 1e-4);
  Matrix<float> inplace = xf;
  norm.normalize(inplace);
  CHECK(inplace == zf);
  norm.denormalize(inplace);
  CHECK(inplace == norm.denormalized(zf));
  Matrix<float> partly = xf;
  auto rows = partly.middleRows(5, 3);
  norm.normalize(rows);
  CHECK(partly.middleRows(5, 3) == zf.middleRows(5, 3));
  CHECK(partly.topRows(5) == xf.topRows(5));
  CHECK(partly.bottomRows(59) == xf.bottomRows(59));
  CHECK(max_abs_diff(norm.denormalize_backward(Matrix<double>::Ones(2, 263)).row(1), norm.stddev()) == 0.0);
  CHECK_THROWS_AS(norm.normalized(Matrix<double>::Zero(2, 259)), fcm::ShapeError);
  CHECK_THROWS_WITH(norm.normalized(Matrix<double>::Zero(2, 259)), Catch::Contains("Normalizer::normalize") && Catch::Contains("263"));
  Matrix<float> narrow = Matrix<float>::Zero(2, 262);
  CHECK_THROWS_WITH(norm.denormalize(narrow), Catch::Contains("Normalizer::denormalize") && Catch::Contains("263"));
  CHECK_THROWS_WITH(norm.denormalize_backward(narrow), Catch::Contains("Normalizer::denormalize_backward") && Catch::Contains("263"));
  // The evaluator's statistics are float64 files (Mean/Std are float32); they load into the same type.
  CHECK(fm::Normalizer::load(dir / "evaluator_t2m_mean.npy", dir / "evaluator_t2m_std.npy").dim() == 263);

  // T2M's feat_bias: std of the root (0:4) and contacts (259:263) divided once, the rest and the mean kept.
  const fm::Normalizer b = norm.with_feature_bias(5.0);
  CHECK(b.stddev()(0) == norm.stddev()(0) / 5.0);
  CHECK(b.stddev()(3) == norm.stddev()(3) / 5.0);
  CHECK(b.stddev()(259) == norm.stddev()(259) / 5.0);
  CHECK(b.stddev()(262) == norm.stddev()(262) / 5.0);
  CHECK(b.stddev()(4) == norm.stddev()(4));
  CHECK(b.stddev()(258) == norm.stddev()(258));
  CHECK(b.mean() == norm.mean());
  CHECK_THROWS_AS(norm.with_feature_bias(0.0), fcm::ConfigError);
  CHECK_THROWS_WITH(fm::Normalizer(fcm::RowVector<double>::Zero(10), fcm::RowVector<double>::Ones(10)).with_feature_bias(5.0),
                    Catch::Contains("with_feature_bias") && Catch::Contains("263"));

  const auto tmp = std::filesystem::temp_directory_path() / ("fcm_motion_norm_" + std::to_string(::getpid()));
  std::filesystem::create_directories(tmp);
  Matrix<double> mean = norm.mean(), sd = norm.stddev();
  fcm::save_npy(tmp / "short.npy", mean.leftCols(262).eval(), {262});
  fcm::save_npy(tmp / "two_d.npy", sd, {1, 263});
  fcm::save_npy(tmp / "column.npy", sd, {263, 1});
  fcm::save_npy(tmp / "ten.npy", sd.leftCols(10).eval(), {10});
  sd(0, 17) = 0.0;
  fcm::save_npy(tmp / "zero_std.npy", sd, {263});
  // (D,) and (1, D) are the same statistics.
  CHECK(fm::Normalizer::load(dir / "Mean.npy", tmp / "two_d.npy").stddev() == norm.stddev());
  CHECK_THROWS_AS(fm::Normalizer::load(tmp / "short.npy", dir / "Std.npy"), fcm::FormatError);
  CHECK_THROWS_WITH(fm::Normalizer::load(tmp / "short.npy", dir / "Std.npy"),
                    Catch::Contains("short.npy") && Catch::Contains("[262]") && Catch::Contains("[263] or [1, 263]"));
  CHECK_THROWS_AS(fm::Normalizer::load(dir / "Mean.npy", tmp / "short.npy"), fcm::FormatError);
  CHECK_THROWS_WITH(fm::Normalizer::load(dir / "Mean.npy", tmp / "short.npy"), Catch::Contains("short.npy") && Catch::Contains("[262]"));
  CHECK_THROWS_AS(fm::Normalizer::load(dir / "Mean.npy", tmp / "column.npy"), fcm::FormatError);
  CHECK_THROWS_WITH(fm::Normalizer::load(dir / "Mean.npy", tmp / "column.npy"),
                    Catch::Contains("column.npy") && Catch::Contains("[263, 1]"));
  CHECK_THROWS_AS(fm::Normalizer::load(dir / "Mean.npy", tmp / "zero_std.npy"), fcm::FormatError);
  CHECK_THROWS_WITH(fm::Normalizer::load(dir / "Mean.npy", tmp / "zero_std.npy"),
                    Catch::Contains("zero_std.npy") && Catch::Contains("std[17]"));
  // dim < 0 takes any D, but the same in both files.
  CHECK(fm::Normalizer::load(tmp / "ten.npy", tmp / "ten.npy", -1).dim() == 10);
  CHECK_THROWS_AS(fm::Normalizer::load(dir / "Mean.npy", tmp / "ten.npy", -1), fcm::FormatError);
  CHECK_THROWS_WITH(fm::Normalizer::load(dir / "Mean.npy", tmp / "ten.npy", -1),
                    Catch::Contains("Mean.npy") && Catch::Contains("ten.npy") && Catch::Contains("263") && Catch::Contains("10"));
  CHECK_THROWS_AS(fm::Normalizer::load(dir / "Mean.npy", tmp / "missing.npy"), std::exception);
  std::filesystem::remove_all(tmp);

  // In-memory statistics: the same rules, as ShapeError naming the index.
  using fcm::RowVector;
  CHECK_THROWS_AS(fm::Normalizer(RowVector<double>::Zero(3), RowVector<double>::Zero(3)), fcm::ShapeError);
  CHECK_THROWS_WITH(fm::Normalizer(RowVector<double>::Zero(3), RowVector<double>::Zero(3)), Catch::Contains("std[0]"));
  const RowVector<double> inf_std = RowVector<double>::Constant(3, std::numeric_limits<double>::infinity());
  CHECK_THROWS_WITH(fm::Normalizer(RowVector<double>::Zero(3), inf_std), Catch::Contains("std[0]"));
  RowVector<double> nan_mean = RowVector<double>::Zero(3);
  nan_mean(2) = std::nan("");
  CHECK_THROWS_WITH(fm::Normalizer(nan_mean, RowVector<double>::Ones(3)), Catch::Contains("mean[2]"));
  CHECK_THROWS_AS(fm::Normalizer(RowVector<double>::Zero(3), RowVector<double>::Ones(4)), fcm::ShapeError);
  CHECK_THROWS_AS(fm::Normalizer(RowVector<double>(0), RowVector<double>(0)), fcm::ShapeError);
}

// ---------------------------------------------------------------------------------------------------------
TEST_CASE("FeaturesToJoints equals recover_from_ric on real data, per sample of a padded batch", "[motion][golden]") {
  // Two clips in one padded batch: the cumulative yaw and root sums must restart per sample.
  const Matrix<double> a = load_rows(golden() / "dataset-1_run_normal_001.features.npy", {15, 263});
  const Matrix<double> b = load_rows(golden() / "dataset-1_walk-back_normal_001.features.npy", {20, 263});
  const fcm::Padding pad(20, {15, 20});
  Matrix<double> x = Matrix<double>::Constant(40, 263, 7.0);  // padding rows hold junk on purpose
  x.topRows(15) = a;
  x.middleRows(20, 20) = b;
  const fm::FeaturesToJoints<double> f2j;
  const Matrix<double> y = f2j.forward(x, pad);
  CHECK(max_abs_diff(y.topRows(15), fm::recover_from_ric(a)) < 1e-12);
  CHECK(max_abs_diff(y.middleRows(20, 20), fm::recover_from_ric(b)) < 1e-12);
  CHECK(y.middleRows(15, 5).cwiseAbs().maxCoeff() == 0.0);
  const Matrix<double> want = load_rows(golden() / "dataset-1_walk-back_normal_001.recovered_joints.npy", {20, 22, 3});
  CHECK(max_abs_diff(y.middleRows(20, 20), want) < 1e-5);
  // Float: long sums are kept in double, so the float map stays at float rounding of the result.
  const fm::FeaturesToJoints<float> f2jf;
  CHECK(max_abs_diff(f2jf.forward(x.cast<float>(), pad).cast<double>(), y) < 1e-5);
  CHECK_THROWS_AS(f2j.forward(x.leftCols(262), pad), fcm::ShapeError);
  CHECK_THROWS_AS(f2j.forward(x.topRows(39), pad), fcm::ShapeError);
}

TEST_CASE("FeaturesToJoints passes the gradient checker", "[motion][gradcheck]") {
  const fcm::Padding pad(5, {5, 3, 1});
  Matrix<double> x = fcm::testing::random_matrix(pad.rows(), 263, 11, 0.7);
  x.col(0) *= 0.5;  // yaw half-angles of moderate size
  const fm::FeaturesToJoints<double> f2j;
  fcm::testing::NoParameters none;
  using Ctx = fm::FeaturesToJoints<double>::Context;
  const auto rep = fcm::testing::check_gradients(
      none, {x},
      [&](const std::vector<Matrix<double>>& in) {
        Ctx c;
        Matrix<double> y = f2j.forward(in[0], pad, &c);
        return std::pair<Matrix<double>, Ctx>(std::move(y), std::move(c));
      },
      [&](const Ctx& c, const Matrix<double>& dy) { return std::vector<Matrix<double>>{f2j.backward(c, dy)}; });
  INFO(rep);
  CHECK(rep.ok);
  // Dims that do not reach the joints (6D, velocities, contacts) and padded rows get exactly zero.
  Ctx c;
  f2j.forward(x, pad, &c);
  const Matrix<double> dx = f2j.backward(c, Matrix<double>::Ones(pad.rows(), 66));
  CHECK(dx.rightCols(263 - 67).cwiseAbs().maxCoeff() == 0.0);
  CHECK(dx.middleRows(8, 2).cwiseAbs().maxCoeff() == 0.0);
  CHECK(dx.bottomRows(4).cwiseAbs().maxCoeff() == 0.0);
  CHECK_THROWS_AS(f2j.backward(c, Matrix<double>::Ones(pad.rows(), 65)), fcm::ShapeError);
}
