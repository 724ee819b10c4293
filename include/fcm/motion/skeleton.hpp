// The 22-joint SMPL body skeleton of HumanML3D, as data: the one place every motion module reads it from.
//
// Source: HumanML3D (EricGuo5513/HumanML3D @ 9176e8f) paramUtil.py (t2m_raw_offsets, t2m_kinematic_chain)
// and motion_representation.ipynb (fid_l/fid_r, face_joint_indx, l_idx1/l_idx2, feet_thre); restated in
// shared/golden/humanml3d/README.md and docs/reference/ml-anchors.md §2.1. Axes: Y up, +Z forward, +X the
// character's left (a character facing +Z has its left joints at +X).
#pragma once

#include "fcm/core/abi.hpp"

#include <array>
#include <cstddef>

namespace fcm::inline FCM_ABI::motion {

inline constexpr int kNumJoints = 22;
inline constexpr double kFps = 20.0;  // HumanML3D's rate; velocities and contacts are per frame at this rate

inline constexpr std::array<const char*, kNumJoints> kJointNames = {
    "pelvis",       "left_hip",       "right_hip",      "spine1",     "left_knee",   "right_knee",
    "spine2",       "left_ankle",     "right_ankle",    "spine3",     "left_foot",   "right_foot",
    "neck",         "left_collar",    "right_collar",   "head",       "left_shoulder", "right_shoulder",
    "left_elbow",   "right_elbow",    "left_wrist",     "right_wrist"};

// Parent of each joint (-1 for the root): each joint's predecessor in its kinematic chain.
inline constexpr std::array<int, kNumJoints> kParents = {-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7,
                                                         8,  9, 9, 9, 12, 13, 14, 16, 17, 18, 19};

// n_raw_offsets: the unit rest direction of the bone from parent(i) to i (the root's is zero). Every entry
// is an axis unit vector, which is why HumanML3D's leg length "max |component|" is a bone length.
inline constexpr std::array<std::array<double, 3>, kNumJoints> kRawOffsets = {{
    {0, 0, 0},  {1, 0, 0},  {-1, 0, 0}, {0, 1, 0},  {0, -1, 0}, {0, -1, 0}, {0, 1, 0},  {0, -1, 0},
    {0, -1, 0}, {0, 1, 0},  {0, 0, 1},  {0, 0, 1},  {0, 1, 0},  {1, 0, 0},  {-1, 0, 0}, {0, 0, 1},
    {0, -1, 0}, {0, -1, 0}, {0, -1, 0}, {0, -1, 0}, {0, -1, 0}, {0, -1, 0}}};

// A kinematic chain: joints[0..size-1], each the parent of the next.
struct KinematicChain {
  std::array<int, 6> joints{};
  int size = 0;
  constexpr int operator[](int k) const { return joints[static_cast<std::size_t>(k)]; }
};

// t2m_kinematic_chain in HumanML3D's traversal order (right leg, left leg, spine->head, right arm, left arm).
// The order matters: inverse kinematics walks the chains in this order, and the two arm chains start at
// spine3 (9) yet take their first bone relative to the root rotation (README step F.5, issue #119).
inline constexpr std::array<KinematicChain, 5> kKinematicChains = {{
    {{0, 2, 5, 8, 11, 0}, 5},
    {{0, 1, 4, 7, 10, 0}, 5},
    {{0, 3, 6, 9, 12, 15}, 6},
    {{9, 14, 17, 19, 21, 0}, 5},
    {{9, 13, 16, 18, 20, 0}, 5},
}};

// Foot joints for the contact labels: (left ankle, left foot) and (right ankle, right foot). The feature
// vector stores contacts in the order fid_l then fid_r: [7, 10, 8, 11].
inline constexpr std::array<int, 2> kFootLeft = {7, 10};
inline constexpr std::array<int, 2> kFootRight = {8, 11};

// face_joint_indx = (right hip, left hip, right shoulder, left shoulder). Step D reads it in that order;
// the IK (step F) unpacks it as (l_hip, r_hip, sdr_r, sdr_l), HumanML3D's acknowledged hip-sign quirk, which
// the features reproduce.
inline constexpr std::array<int, 4> kFaceJoints = {2, 1, 17, 16};

// l_idx1, l_idx2: right knee and right ankle, whose bones (thigh, shin) define the leg length used to scale
// the root trajectory when retargeting to the target skeleton.
inline constexpr int kLegJoint1 = 5;
inline constexpr int kLegJoint2 = 8;

// feet_thre: a foot joint is in contact when its squared per-frame displacement (m^2, at 20 fps) is below.
inline constexpr double kFeetThreshold = 0.002;

}  // namespace fcm::motion
