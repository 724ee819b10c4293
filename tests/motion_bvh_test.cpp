// BVH in and out: the parser on real-world quirks and every error path, forward kinematics against
// hand-computed positions, the joint maps (Bandai golden joints, CMU sanity), resampling, and the exporter's
// round trips (real clips, golden joints, a synthetic 450-degree circle walk), plus Blender's importer when
// blender is installed.
#include <fcm/io/npy.hpp>
#include <fcm/motion/bvh.hpp>
#include <fcm/motion/bvh_export.hpp>
#include <fcm/motion/bvh_map.hpp>
#include <fcm/motion/facing.hpp>
#include <fcm/motion/gltf_export.hpp>
#include <fcm/motion/retarget.hpp>
#include <fcm/motion/rig_map_json.hpp>

#include "support/paths.hpp"

#include <catch2/catch.hpp>

#include "support/temp_dir.hpp"

#include <Eigen/Geometry>

#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <tuple>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <sstream>
#include <string>
#include <vector>

namespace fs = std::filesystem;
using Catch::Matchers::Contains;
using fcm::FormatError;
using fcm::Index;
using fcm::Matrix;
using namespace fcm::motion;

namespace {

struct TempDir : fcm::test::TempDir {
  TempDir() : fcm::test::TempDir("fcm-bvh-test") {}
};


void write_text(const fs::path& p, const std::string& s) {
  std::ofstream f(p, std::ios::binary);
  f << s;
}

std::string crlf(const std::string& s) {
  std::string o;
  for (char c : s) {
    if (c == '\n') o += '\r';
    o += c;
  }
  return o;
}

void report(const std::string& line) { std::cout << "[motion_bvh] " << line << "\n"; }

std::string fmt(double v) {
  char b[32];
  std::snprintf(b, sizeof b, "%.3g", v);
  return b;
}

Eigen::Vector3d at(const Matrix<double>& m, Index t, int j) { return m.block<1, 3>(t, 3 * j).transpose(); }

// The golden <clip>.joints.npy as [T, 66].
Matrix<double> golden_joints(const std::string& clip) {
  const auto a = fcm::load_npy<double>(fcm::test::golden_dir() / "humanml3d" / (clip + ".joints.npy"));
  REQUIRE(a.shape.size() == 3);
  REQUIRE(a.shape[1] == 22);
  REQUIRE(a.shape[2] == 3);
  return Eigen::Map<const Matrix<double>>(a.data.data(), a.shape[0], 66);
}

fs::path bandai_bvh(const std::string& clip) {
  return fcm::test::data_dir() / "bandai" / clip.substr(0, 9) / "data" / (clip + ".bvh");
}

// Exports, writes the text, parses it back and imports with the smpl22 preset at the same rate.
Matrix<double> round_trip(const Matrix<double>& joints, const ExportOptions& opt, Bvh* parsed = nullptr) {
  const std::string text = format_smpl22_bvh(joints, opt);
  Bvh b = parse_bvh(text, "exported.bvh");
  ImportOptions io;
  io.target_fps = 0;
  ImportedMotion m = import_smpl22(b, smpl22_joint_map(), io, "exported.bvh");
  REQUIRE(m.fps == Approx(opt.fps));
  if (parsed) *parsed = std::move(b);
  return m.joints;
}

double max_bone_length_deviation(const Matrix<double>& j) {
  double worst = 0;
  for (int c = 1; c < kNumJoints; ++c) {
    std::vector<double> l;
    for (Index t = 0; t < j.rows(); ++t) l.push_back((at(j, t, c) - at(j, t, kParents[static_cast<size_t>(c)])).norm());
    std::sort(l.begin(), l.end());
    const double med = l.size() % 2 ? l[l.size() / 2] : 0.5 * (l[l.size() / 2 - 1] + l[l.size() / 2]);
    for (double x : l) worst = std::max(worst, std::abs(x - med));
  }
  return worst;
}

const char* kGoldenClips[] = {"dataset-2_walk-turn-left_normal_001", "dataset-2_wave-right-hand_normal_001",
                              "dataset-1_run_normal_001", "dataset-1_walk-back_normal_001"};

// A small rig used by several tests: ROOT with 6 channels, a child with 3, an End Site.
const char* kTinyBvh =
    "HIERARCHY\n"
    "ROOT Hips\n"
    "{\n"
    "  OFFSET 0 0 0\n"
    "  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n"
    "  JOINT Spine\n"
    "  {\n"
    "    OFFSET 0 10 0\n"
    "    CHANNELS 3 Zrotation Xrotation Yrotation\n"
    "    End Site\n"
    "    {\n"
    "      OFFSET 0 5 0\n"
    "    }\n"
    "  }\n"
    "}\n"
    "MOTION\n"
    "Frames: 2\n"
    "Frame Time: 0.05\n"
    "0 0 0 0 0 0 0 0 0\n"
    "1 2 3 90 0 0 0 0 0\n";

}  // namespace

TEST_CASE("BVH parser reads CRLF, tabs, odd channel orders, child position channels, End Sites and the frame time", "[bvh]") {
  const std::string text =
      "\xEF\xBB\xBFHIERARCHY  \n"
      "ROOT\tHips\n"
      "{\n"
      "\tOFFSET\t1.5   -2\t+3e-1\n"
      "\tCHANNELS 6 Zrotation Xposition Yrotation Yposition Xrotation Zposition\n"
      "\tJOINT Left Up Leg {\n"
      "\t\tOFFSET 0.1 -0.2 0.3\n"
      "\t\tCHANNELS 4 Yposition xrotation Zrotation Yrotation\n"
      "\t\tEnd Site toe\n"
      "\t\t{\n"
      "\t\t\tOFFSET 0 0 1\n"
      "\t\t}\n"
      "\t}\n"
      "\tJOINT Chest\n"
      "\t{\n"
      "\t\tOFFSET 0 1 0\n"
      "\t}\n"
      "}\n"
      "MOTION\n"
      "Frames:\t3\n"
      "Frame Time:\t0.0333333\n"
      "1 2 3 4 5 6   7 8 9 10\n"
      "\n"
      "\t11 12 13 14 15 16 17 18 19 20  \n"
      "21 22 23 24 25 26 27 28 29 30\n"
      "\n\n   \n";
  for (const std::string& variant : {crlf(text), text}) {
    const Bvh b = parse_bvh(variant, "quirks.bvh");
    REQUIRE(b.joints.size() == 3);
    CHECK(b.joints[0].name == "Hips");
    CHECK(b.joints[1].name == "Left Up Leg");
    CHECK(b.joints[2].name == "Chest");
    CHECK(b.joints[0].parent == -1);
    CHECK(b.joints[1].parent == 0);
    CHECK(b.joints[2].parent == 0);
    CHECK(b.joints[0].offset.isApprox(Eigen::Vector3d(1.5, -2, 0.3)));
    CHECK(b.joints[0].channels == std::vector<BvhChannel>{BvhChannel::Zrotation, BvhChannel::Xposition, BvhChannel::Yrotation,
                                                          BvhChannel::Yposition, BvhChannel::Xrotation, BvhChannel::Zposition});
    CHECK(b.joints[1].channels == std::vector<BvhChannel>{BvhChannel::Yposition, BvhChannel::Xrotation, BvhChannel::Zrotation,
                                                          BvhChannel::Yrotation});
    CHECK(b.joints[2].channels.empty());
    CHECK(b.joints[0].first_channel == 0);
    CHECK(b.joints[1].first_channel == 6);
    CHECK(b.joints[2].first_channel == 10);
    REQUIRE(b.joints[1].end_site);
    CHECK(*b.joints[1].end_site == Eigen::Vector3d(0, 0, 1));
    CHECK_FALSE(b.joints[0].end_site);
    CHECK(b.joints[1].line == 6);
    CHECK(b.frame_time == 0.0333333);
    CHECK(source_fps(b.frame_time) == 30.0);
    REQUIRE(b.frames() == 3);
    REQUIRE(b.channel_count() == 10);
    for (Index f = 0; f < 3; ++f)
      for (Index c = 0; c < 10; ++c) CHECK(b.motion(f, c) == static_cast<double>(10 * f + c + 1));
  }
  // Lone CR line ends (old Mac files) and "Frames :" / "Frame Time :" spacing.
  std::string cr = kTinyBvh;
  std::replace(cr.begin(), cr.end(), '\n', '\r');
  const Bvh b = parse_bvh(cr, "cr.bvh");
  CHECK(b.frames() == 2);
  CHECK(b.motion(1, 3) == 90);
  // A skeleton without channels has frames but no values.
  const Bvh still = parse_bvh("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\n}\nMOTION\nFrames: 2\nFrame Time: 0.1\n", "still.bvh");
  CHECK(still.frames() == 2);
  CHECK(still.channel_count() == 0);
  CHECK(forward_kinematics(still).rows() == 2);
  std::string spaced = kTinyBvh;
  spaced.replace(spaced.find("Frames:"), 7, "Frames :");
  spaced.replace(spaced.find("Frame Time:"), 11, "Frame  Time :");
  CHECK(parse_bvh(spaced, "spaced.bvh").frame_time == 0.05);
}

TEST_CASE("BVH forward kinematics matches hand-computed positions", "[bvh]") {
  SECTION("rotations compose intrinsically in the listed order; offsets rotate with the parent") {
    // Frame 1: root at (1, 2, 3), Zrotation 90 -> the Spine offset (0, 10, 0) becomes (-10, 0, 0).
    const Bvh b = parse_bvh(kTinyBvh, "tiny.bvh");
    FkOptions o;
    o.end_sites = true;
    const Matrix<double> p = forward_kinematics(b, o);
    REQUIRE(p.rows() == 2);
    REQUIRE(p.cols() == 9);
    CHECK((at(p, 0, 0) - Eigen::Vector3d(0, 0, 0)).norm() < 1e-12);
    CHECK((at(p, 0, 1) - Eigen::Vector3d(0, 10, 0)).norm() < 1e-12);
    CHECK((at(p, 0, 2) - Eigen::Vector3d(0, 15, 0)).norm() < 1e-12);
    CHECK((at(p, 1, 0) - Eigen::Vector3d(1, 2, 3)).norm() < 1e-12);
    CHECK((at(p, 1, 1) - Eigen::Vector3d(-9, 2, 3)).norm() < 1e-12);
    CHECK((at(p, 1, 2) - Eigen::Vector3d(-14, 2, 3)).norm() < 1e-12);
    CHECK(forward_kinematics(b).cols() == 6);
  }
  SECTION("Zrotation 90 then Xrotation 90 is Rz * Rx (intrinsic), not Rx * Rz") {
    // Rz(90) Rx(90) (0, 0, 1) = Rz(90) (0, -1, 0) = (1, 0, 0); the extrinsic reading would give (0, -1, 0).
    const std::string t =
        "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 2 Zrotation Xrotation\nJOINT b\n{\nOFFSET 0 0 1\nCHANNELS 0\n}\n}\n"
        "MOTION\nFrames: 1\nFrame Time: 0.1\n90 90\n";
    const Matrix<double> p = forward_kinematics(parse_bvh(t, "order.bvh"));
    CHECK((at(p, 0, 1) - Eigen::Vector3d(1, 0, 0)).norm() < 1e-12);
  }
  SECTION("a child's position channel replaces its OFFSET component (or adds to it on request)") {
    // Joint b: OFFSET (1, 2, 3), channel Yposition = 7, under a root rotated Yrotation 90 at (10, 0, 0).
    const std::string t =
        "HIERARCHY\nROOT a\n{\nOFFSET 100 100 100\nCHANNELS 4 Xposition Yposition Zposition Yrotation\n"
        "JOINT b\n{\nOFFSET 1 2 3\nCHANNELS 2 Yposition Xrotation\nEnd Site\n{\nOFFSET 0 0 1\n}\n}\n}\n"
        "MOTION\nFrames: 1\nFrame Time: 0.1\n10 0 0 90 7 90\n";
    const Bvh b = parse_bvh(t, "childpos.bvh");
    FkOptions o;
    o.end_sites = true;
    const Matrix<double> p = forward_kinematics(b, o);
    // Ry(90) (x, y, z) = (z, y, -x). Replace: t_b = (1, 7, 3) -> (3, 7, -1) + (10, 0, 0).
    CHECK((at(p, 0, 0) - Eigen::Vector3d(10, 0, 0)).norm() < 1e-12);
    CHECK((at(p, 0, 1) - Eigen::Vector3d(13, 7, -1)).norm() < 1e-12);
    // Tip: G_b = Ry(90) Rx(90); Rx(90) (0, 0, 1) = (0, -1, 0); Ry(90) keeps it: (13, 6, -1).
    CHECK((at(p, 0, 2) - Eigen::Vector3d(13, 6, -1)).norm() < 1e-12);
    o.position_channels = PositionChannels::add_to_offset;
    const Matrix<double> q = forward_kinematics(b, o);
    // Add: root (110, 100, 100); t_b = (1, 9, 3) -> (3, 9, -1).
    CHECK((at(q, 0, 0) - Eigen::Vector3d(110, 100, 100)).norm() < 1e-12);
    CHECK((at(q, 0, 1) - Eigen::Vector3d(113, 109, 99)).norm() < 1e-12);
  }
}

TEST_CASE("BVH parse errors name the file, the line and what was expected", "[bvh]") {
  TempDir dir;
  struct Case {
    const char* what;
    std::string text;
    int line;
    const char* message;
  };
  const std::string head = "HIERARCHY\nROOT Hips\n{\nOFFSET 0 0 0\nCHANNELS 3 Xposition Yposition Zposition\n";
  const std::string tail = "}\nMOTION\nFrames: 2\nFrame Time: 0.05\n";  // + two frames of 3 values
  const std::string frames = "1 2 3\n4 5 6\n";
  const std::vector<Case> cases = {
      {"empty", "", 1, "empty file, expected 'HIERARCHY'"},
      {"no HIERARCHY", "HIERARCH\nROOT a\n", 1, "expected 'HIERARCHY' at the start of the file, got 'HIERARCH'"},
      {"no ROOT", "HIERARCHY\nJOINT a\n", 2, "expected 'ROOT' after 'HIERARCHY', got 'JOINT'"},
      {"no name", "HIERARCHY\nROOT\n{\n", 2, "expected a joint name after ROOT"},
      {"no '{'", head + "JOINT Spine\nOFFSET 0 1 0\n", 7, "expected '{' after JOINT name 'Spine', got 'OFFSET'"},
      {"bad OFFSET", head + "JOINT Spine\n{\nOFFSET 0 x 0\n", 8, "expected 3 numbers after OFFSET of joint 'Spine', got 'x'"},
      {"NaN OFFSET", head + "JOINT Spine\n{\nOFFSET 0 nan 0\n", 8, "non-finite value 'nan' in OFFSET of joint 'Spine'"},
      {"unknown channel", "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 2 Xposition Wrotation\n", 5,
       "unknown channel 'Wrotation' in joint 'a' (expected Xposition, Yposition, Zposition, Xrotation, Yrotation or Zrotation)"},
      {"repeated channel", "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 2 Xrotation Xrotation\n", 5,
       "channel 'Xrotation' listed twice in joint 'a'"},
      {"channel count", "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS seven\n", 5,
       "expected a channel count 0..6 after CHANNELS of joint 'a', got 'seven'"},
      {"duplicate name", head + "JOINT Hips\n", 6, "duplicate joint name 'Hips' (first defined at line 2)"},
      {"no OFFSET", head + "JOINT Spine\n{\nCHANNELS 0\n}\n", 9, "joint 'Spine' has no OFFSET (expected 'OFFSET x y z' before '}')"},
      {"stray token", head + "SCALE 2\n", 6, "unexpected 'SCALE' in joint 'Hips' (expected OFFSET, CHANNELS, JOINT, End Site or '}')"},
      {"End without Site", head + "End Tip\n", 6, "expected 'Site' after 'End', got 'Tip'"},
      {"End Site without OFFSET", head + "End Site\n{\n}\n", 8, "the End Site of joint 'Hips' has no OFFSET"},
      {"CHANNELS after a child", "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nJOINT b\n{\nOFFSET 0 1 0\n}\nCHANNELS 0\n", 9,
       "CHANNELS of joint 'a' must come before its child joints"},
      {"unclosed", head, 5, "unexpected end of file, joint 'Hips' (line 2) is not closed with '}'"},
      {"second ROOT", head + "}\nROOT b\n", 7, "expected 'MOTION' after the hierarchy (one ROOT per file), got 'ROOT'"},
      {"no Frames", head + "}\nMOTION\nFrame Time: 0.1\n", 8, "expected 'Frames:' after 'MOTION', got 'Frame Time:'"},
      {"bad frame count", head + "}\nMOTION\nFrames: -2\n", 8, "expected a non-negative integer frame count after 'Frames:', got '-2'"},
      {"missing frame count", head + "}\nMOTION\nFrames:\n2\n", 8, "expected the frame count after 'Frames:'"},
      {"no Frame Time", head + "}\nMOTION\nFrames: 2\n1 2 3\n", 9, "expected 'Frame Time:' after the frame count, got '1 2 3'"},
      {"zero frame time", head + "}\nMOTION\nFrames: 2\nFrame Time: 0\n", 9,
       "expected a positive frame time in seconds after 'Frame Time:', got '0'"},
      {"too few values", head + tail + "1 2 3\n4 5\n", 11, "frame 1 has 2 values, expected 3 (one per channel)"},
      {"too many values", head + tail + "1 2 3 4\n4 5 6\n", 10, "frame 0 has 4 values, expected 3 (one per channel)"},
      {"NaN value", head + tail + "1 2 3\n4 NaN 6\n", 11,
       "non-finite value 'NaN' (NaN or infinity) in frame 1, value 1 (Yposition of joint 'Hips')"},
      {"infinite value", head + tail + "1 2 -inf\n4 5 6\n", 10, "non-finite value '-inf' (NaN or infinity) in frame 0, value 2"},
      {"not a number", head + tail + "1 2 3\n4 5 6.0.1\n", 11, "expected a number in frame 1, value 2 (Zposition of joint 'Hips'), got '6.0.1'"},
      {"out of range", head + tail + "1 2 3\n4 5 1e999\n", 11, "value '1e999' out of range in frame 1, value 2"},
      {"fewer frames", head + tail + "1 2 3\n\n", 11, "'Frames:' (line 8) declares 2 frames but the file has 1 frame lines"},
      {"corrupt frame count", head + "}\nMOTION\nFrames: 99999999999\nFrame Time: 0.05\n1 2 3\n", 10,
       "'Frames:' (line 8) declares 99999999999 frames but the file has 1 frame lines"},
      {"more frames", head + tail + frames + "7 8 9\n", 12, "more frame lines than the 2 declared by 'Frames:' (line 8)"},
      {"junk after frame time", head + "}\nMOTION\nFrames: 2\nFrame Time: 0.05 fps\n", 9, "unexpected 'fps' after the frame time"},
  };
  // The well-formed base parses.
  CHECK(parse_bvh(head + tail + frames, "ok.bvh").frames() == 2);
  for (const Case& c : cases) {
    INFO(c.what);
    const fs::path p = dir / "bad.bvh";
    write_text(p, c.text);
    try {
      read_bvh(p);
      FAIL("no FormatError for: " << c.what);
    } catch (const FormatError& e) {
      const std::string msg = e.what();
      CHECK_THAT(msg, Contains("BVH '" + p.string() + "' line " + std::to_string(c.line) + ": "));
      CHECK_THAT(msg, Contains(c.message));
    }
    // CRLF must not change the line numbers.
    try {
      parse_bvh(crlf(c.text), "crlf.bvh");
      FAIL("no FormatError (CRLF) for: " << c.what);
    } catch (const FormatError& e) {
      CHECK_THAT(std::string(e.what()), Contains("BVH 'crlf.bvh' line " + std::to_string(c.line) + ": "));
    }
  }
  CHECK_THROWS_AS(read_bvh(dir / "missing.bvh"), fcm::IoError);
}

TEST_CASE("BVH writer round-trips exactly, formats fixed decimals, and writes atomically", "[bvh]") {
  TempDir dir;
  Bvh b = parse_bvh(kTinyBvh, "tiny.bvh");
  b.motion(1, 4) = 1.0 / 3.0;
  b.motion(1, 5) = -1e-300;
  b.joints[1].offset = Eigen::Vector3d(0.1, 10.000000000000002, -7e-5);
  b.frame_time = 1.0 / 120.0;
  const std::string text = format_bvh(b);
  const Bvh r = parse_bvh(text, "rt.bvh");
  REQUIRE(r.joints.size() == b.joints.size());
  for (size_t j = 0; j < b.joints.size(); ++j) {
    CHECK(r.joints[j].name == b.joints[j].name);
    CHECK(r.joints[j].parent == b.joints[j].parent);
    CHECK(r.joints[j].offset == b.joints[j].offset);
    CHECK(r.joints[j].channels == b.joints[j].channels);
    CHECK(r.joints[j].end_site == b.joints[j].end_site);
  }
  CHECK(r.frame_time == b.frame_time);
  CHECK(r.motion == b.motion);
  // One statement per line, as line-based readers (Blender's) require.
  CHECK_THAT(text, Contains("\tJOINT Spine\n\t{\n\t\tOFFSET 0.1 10.000000000000002 -7e-05\n\t\tCHANNELS 3 Zrotation Xrotation Yrotation\n"));
  CHECK_THAT(text, Contains("\t\tEnd Site\n\t\t{\n\t\t\tOFFSET 0 5 0\n\t\t}\n"));
  CHECK_THAT(text, Contains("MOTION\nFrames: 2\nFrame Time: 0.008333333333333333\n"));
  const std::string fixed = format_bvh(b, BvhWriteOptions{3});
  CHECK_THAT(fixed, Contains("\n1.000 2.000 3.000 90.000 0.333 0.000 0.000 0.000 0.000\n"));  // never "-0.000"

  // Joints need not be in depth-first order: the writer emits depth-first and permutes the columns.
  Bvh shuffled;
  shuffled.frame_time = 0.1;
  shuffled.joints.resize(3);
  shuffled.joints[0] = {"root", -1, Eigen::Vector3d(0, 0, 0), {BvhChannel::Yrotation}, 0, std::nullopt, 0};
  shuffled.joints[1] = {"a", 0, Eigen::Vector3d(1, 0, 0), {BvhChannel::Xrotation}, 0, std::nullopt, 0};
  shuffled.joints[2] = {"b", 0, Eigen::Vector3d(0, 1, 0), {BvhChannel::Zrotation}, 0, std::nullopt, 0};
  shuffled.joints[0].first_channel = 2;  // columns: a, b, root
  shuffled.joints[1].first_channel = 0;
  shuffled.joints[2].first_channel = 1;
  shuffled.motion.resize(1, 3);
  shuffled.motion << 10, 20, 30;
  const Bvh s = parse_bvh(format_bvh(shuffled), "s.bvh");
  CHECK(s.motion(0, 0) == 30);
  CHECK(s.motion(0, 1) == 10);
  CHECK(s.motion(0, 2) == 20);
  CHECK(forward_kinematics(s).isApprox(forward_kinematics(shuffled)));

  const fs::path out = dir / "out.bvh";
  write_bvh(out, b);
  CHECK(read_bvh(out).motion == b.motion);
  CHECK(dir.entry_count() == 1);
  // Invalid content is rejected before anything is written: the old file stays, no temporary remains.
  Bvh bad = b;
  bad.motion(0, 2) = std::nan("");
  CHECK_THROWS_WITH(write_bvh(out, bad), Contains("non-finite motion value at frame 0, column 2"));
  bad = b;
  bad.joints[1].name = "Hips";
  CHECK_THROWS_WITH(write_bvh(out, bad), Contains("duplicate joint name"));
  bad = b;
  bad.motion.resize(2, 8);
  CHECK_THROWS_WITH(write_bvh(out, bad), Contains("motion must be [frames, 9]"));
  bad = b;
  bad.joints[0].name = "two  spaces";
  CHECK_THROWS_AS(write_bvh(out, bad), fcm::ShapeError);
  CHECK(read_bvh(out).motion == b.motion);
  CHECK(dir.entry_count() == 1);
  CHECK_THROWS_AS(write_bvh(dir / "no-such-dir" / "x.bvh", b), fcm::IoError);
}

TEST_CASE("Frame rates and resampling follow bvh_to_smpl22.py", "[bvh]") {
  CHECK(source_fps(0.0333333) == 30.0);
  CHECK(source_fps(0.0083333) == 120.0);
  CHECK(source_fps(0.008333) == Approx(120.0048).epsilon(1e-6));  // outside the script's 1e-3 ...
  CHECK(source_fps(0.008333, 0.01) == 120.0);                      // ... inside the cmu preset's 0.01
  CHECK(source_fps(0.05) == 20.0);
  CHECK_THROWS_AS(source_fps(0.0), fcm::ConfigError);

  Matrix<double> x(7, 2);
  for (Index f = 0; f < 7; ++f) x.row(f) << static_cast<double>(f * f), static_cast<double>(-f);
  const Matrix<double> y = resample_linear(x, 30, 20);  // N = floor(6 * 2 / 3) + 1 = 5, s = 0, 1.5, 3, 4.5, 6
  REQUIRE(y.rows() == 5);
  CHECK(y(0, 0) == 0);
  CHECK(y(1, 0) == 0.5 * (1 + 4));
  CHECK(y(2, 0) == 9);
  CHECK(y(3, 0) == 0.5 * (16 + 25));
  CHECK(y(4, 0) == 36);
  CHECK(y(3, 1) == -4.5);
  CHECK(resampled_frames(8, 30, 20) == 5);  // the last source frame is dropped when it falls between
  CHECK(resampled_frames(343, 120, 20) == 58);
  CHECK(resampled_frames(0, 30, 20) == 0);
  CHECK(resample_linear(x, 20, 20) == x);
  const Matrix<double> up = resample_linear(x, 20, 40);  // 13 frames, odd ones midpoints
  REQUIRE(up.rows() == 13);
  CHECK(up(1, 0) == 0.5);
  CHECK(up(12, 0) == 36);
  CHECK_THROWS_AS(resample_linear(x, 0, 20), fcm::ConfigError);
}

TEST_CASE("Bandai BVH -> SMPL-22 with the bandai preset reproduces the golden <clip>.joints.npy", "[bvh][golden]") {
  for (const char* clip : kGoldenClips) {
    INFO(clip);
    const ImportedMotion m = read_bvh_smpl22(bandai_bvh(clip), bandai_joint_map());
    const Matrix<double> g = golden_joints(clip);
    CHECK(m.source_fps == 30.0);
    CHECK(m.fps == 20.0);
    CHECK(m.naming == "bandai");
    REQUIRE(m.joints.rows() == g.rows());
    CHECK(m.joints.rows() == resampled_frames(m.source_frames, 30, 20));
    const double diff = (m.joints - g).cwiseAbs().maxCoeff();
    report(std::string("golden ") + clip + ": " + std::to_string(m.source_frames) + " frames @30 -> " +
           std::to_string(m.joints.rows()) + " @20, max |ours - joints.npy| = " + fmt(diff) + " m");
    CHECK(diff <= 1e-5);
  }
  // A map's unit scale and axis change apply to every joint: a Z-up, millimetre variant of the same map.
  JointMap zup = bandai_joint_map();
  zup.name = "bandai, Z up, mm";
  zup.unit_scale = 10.0;  // cm -> mm
  zup.axes << 1, 0, 0, 0, 0, -1, 0, 1, 0;  // Y up -> Z up: (x, y, z) -> (x, -z, y)
  const ImportedMotion m = read_bvh_smpl22(bandai_bvh(kGoldenClips[2]), zup);
  const Matrix<double> g = golden_joints(kGoldenClips[2]);
  REQUIRE(m.joints.rows() == g.rows());
  double worst = 0;
  for (Index t = 0; t < g.rows(); ++t)
    for (int j = 0; j < kNumJoints; ++j) {
      const Eigen::Vector3d p = at(g, t, j) * 1000.0;
      worst = std::max(worst, (at(m.joints, t, j) - Eigen::Vector3d(p.x(), -p.z(), p.y())).cwiseAbs().maxCoeff());
    }
  CHECK(worst < 1e-2);  // 1e-5 m in mm
}

TEST_CASE("CMU import: 20 fps frame count, metres, a plausible body with the feet on the floor", "[bvh][cmu]") {
  const fs::path dir = fcm::test::data_dir() / "cmu" / "bvh";
  struct Clip {
    const char* file;
    const char* naming;
  };
  for (const Clip& c : {Clip{"02_01.bvh", "cmu (LeftUpLeg/Spine1/LeftArm naming)"},
                        Clip{"131_02.bvh", "cmu (LeftHip/Chest2/LeftShoulder naming)"}}) {
    INFO(c.file);
    const Bvh b = read_bvh(dir / c.file);
    REQUIRE(b.joints.size() == 31);
    const ImportedMotion m = import_smpl22(b, joint_map_preset("cmu"), {}, c.file);
    CHECK(m.naming == c.naming);
    CHECK(m.source_fps == 120.0);
    CHECK(m.fps == 20.0);
    CHECK(m.joints.rows() == (b.frames() - 1) / 6 + 1);
    const Matrix<double>& j = m.joints;
    auto mean_len = [&](int a, int p) {
      double s = 0;
      for (Index t = 0; t < j.rows(); ++t) s += (at(j, t, a) - at(j, t, p)).norm();
      return s / static_cast<double>(j.rows());
    };
    // Thigh + shin is ~0.49 of the stature (anthropometric tables), and every SMPL bone has a length.
    const double stature = (mean_len(4, 1) + mean_len(7, 4)) / 0.491;
    double lowest = 1e9, head_above_feet = 0, left_cos = 0;
    for (Index t = 0; t < j.rows(); ++t) {
      double foot = 1e9;
      for (int f : {7, 8, 10, 11}) foot = std::min(foot, j(t, 3 * f + 1));
      lowest = std::min(lowest, foot);
      head_above_feet = std::max(head_above_feet, j(t, 3 * 15 + 1) - foot);
      Eigen::Vector3d fwd = at(j, t, 10) - at(j, t, 7) + at(j, t, 11) - at(j, t, 8);
      fwd.y() = 0;
      const Eigen::Vector3d left = Eigen::Vector3d::UnitY().cross(fwd);
      const Eigen::Vector3d across = at(j, t, 1) - at(j, t, 2) + at(j, t, 16) - at(j, t, 17);
      left_cos += left.dot(across) / (left.norm() * across.norm()) / static_cast<double>(j.rows());
    }
    report(std::string("cmu ") + c.file + ": " + std::to_string(b.frames()) + " frames @120 -> " + std::to_string(j.rows()) +
           " @20; stature ~" + fmt(stature) + " m, head joint up to " + fmt(head_above_feet) + " m above the feet, lowest foot joint " +
           fmt(lowest) + " m, cos(left, up x forward) " + fmt(left_cos));
    CHECK(stature > 1.5);
    CHECK(stature < 1.9);
    CHECK(head_above_feet > 1.2);
    CHECK(head_above_feet < 1.8);
    CHECK(lowest > -0.05);
    CHECK(lowest < 0.10);
    CHECK(left_cos > 0.8);
    for (int a = 1; a < kNumJoints; ++a) CHECK(mean_len(a, kParents[static_cast<size_t>(a)]) > 0.03);
  }
  const Bvh cmu = read_bvh(dir / "02_01.bvh");
  CHECK_THROWS_WITH(import_smpl22(cmu, bandai_joint_map(), {}, "02_01.bvh"),
                    Contains("BVH '02_01.bvh': joint map 'bandai' does not fit this skeleton; naming 'bandai' lacks 'UpperLeg_L'"));
  CHECK_THROWS_WITH(joint_map_preset("mixamo"), Contains("expected 'bandai', 'cmu' or 'smpl22'"));
}

TEST_CASE("Euler angles from matrices in all six orders, continuous across frames", "[bvh][export]") {
  const std::vector<std::array<int, 3>> orders = {{0, 1, 2}, {0, 2, 1}, {1, 0, 2}, {1, 2, 0}, {2, 0, 1}, {2, 1, 0}};
  auto compose = [](const std::array<int, 3>& o, const Eigen::Vector3d& e) {
    const double deg = 180.0 / 3.14159265358979323846;  // axis_rotation takes degrees, e is in radians
    return Eigen::Matrix3d(axis_rotation(o[0], e[0] * deg) * axis_rotation(o[1], e[1] * deg) * axis_rotation(o[2], e[2] * deg));
  };
  double worst = 0;
  for (const auto& o : orders) {
    for (int n = 0; n < 200; ++n) {
      Eigen::Vector3d e(std::sin(1.3 * n) * 3.0, std::cos(0.7 * n) * 1.5, std::sin(2.1 * n + 1) * 3.0);
      if (n % 10 == 0) e[1] = (n % 20 ? 1 : -1) * 1.5707963267948966;  // gimbal lock
      const Eigen::Matrix3d r = compose(o, e);
      const Eigen::Vector3d a = euler_from_matrix(r, o);
      CHECK(std::abs(a[1]) <= 1.5707963267948966 + 1e-12);
      worst = std::max(worst, (compose(o, a) - r).cwiseAbs().maxCoeff());
      const Eigen::Vector3d prev = e + Eigen::Vector3d(0.01, -0.01, 0.02) + Eigen::Vector3d(2, -4, 6) * 3.14159265358979323846;
      const Eigen::Vector3d b = euler_from_matrix(r, o, &prev);
      worst = std::max(worst, (compose(o, b) - r).cwiseAbs().maxCoeff());
      if (n % 10) CHECK((b - prev).cwiseAbs().maxCoeff() < 0.05);  // picks the solution near the previous one
    }
  }
  CHECK(worst < 1e-9);
}

TEST_CASE("Export round trip: Bandai clips at their own 30 fps come back within 1 mm", "[bvh][export]") {
  for (const char* clip : {"dataset-2_walk-turn-left_normal_001", "dataset-2_wave-right-hand_normal_001"}) {
    INFO(clip);
    ImportOptions io;
    io.target_fps = 0;
    const ImportedMotion src = read_bvh_smpl22(bandai_bvh(clip), bandai_joint_map(), io);
    REQUIRE(src.fps == 30.0);
    ExportOptions opt;
    opt.fps = 30;
    Bvh parsed;
    const Matrix<double> back = round_trip(src.joints, opt, &parsed);
    const double err = (back - src.joints).cwiseAbs().maxCoeff();
    report(std::string("export round trip ") + clip + " @30 fps (rigid bones): max error " + fmt(err) + " m");
    CHECK(err < 1e-3);
    CHECK(err < 1e-5);  // only the 6 written decimals remain
    // The layout the brief asks for: root 6 channels (position + rotation), every other joint 3 rotations.
    REQUIRE(parsed.joints.size() == 22);
    CHECK(parsed.joints[0].name == "pelvis");
    CHECK(parsed.joints[0].channels.size() == 6);
    CHECK(parsed.joints[0].channels[3] == BvhChannel::Yrotation);
    for (size_t k = 1; k < parsed.joints.size(); ++k) {
      CHECK(parsed.joints[k].channels.size() == 3);
      for (BvhChannel ch : parsed.joints[k].channels) CHECK(is_rotation(ch));
    }
    CHECK(parsed.frame_time == 1.0 / 30.0);
  }
}

TEST_CASE("Export round trip of the golden 20 fps joints: bone translations make it exact", "[bvh][export][golden]") {
  for (const char* clip : {"dataset-2_walk-turn-left_normal_001", "dataset-1_walk-back_normal_001"}) {
    INFO(clip);
    const Matrix<double> g = golden_joints(clip);
    const double dev = max_bone_length_deviation(g);
    ExportOptions opt;
    const double err_rot = (round_trip(g, opt) - g).cwiseAbs().maxCoeff();
    opt.bone_translations = true;
    Bvh parsed;
    const double err_exact = (round_trip(g, opt, &parsed) - g).cwiseAbs().maxCoeff();
    report(std::string("export round trip ") + clip + " golden @20 fps: rotations only " + fmt(err_rot) +
           " m (its interpolated frames change bone lengths by up to " + fmt(dev) + " m), with bone translations " + fmt(err_exact) + " m");
    // Fixed bone lengths cannot follow the interpolated frames; the error is that length change, no more.
    CHECK(err_rot <= dev + 5e-4);
    CHECK(err_exact < 1e-3);
    CHECK(err_exact < 1e-5);
    for (const auto& j : parsed.joints) CHECK(j.channels.size() == 6);
  }
}

namespace {

// A synthetic walk around a circle, 450 degrees of turning, from a hand-made rig (not axis aligned, so the
// exporter's rest pose differs from it) moved by local rotations: rigid by construction.
Matrix<double> circle_walk(Index frames) {
  const double off[22][3] = {{0, 0, 0},         {0.07, -0.08, 0.0},   {-0.07, -0.08, 0.0},  {0, 0.10, -0.02},
                             {0.01, -0.38, 0.01}, {-0.01, -0.38, 0.01}, {0, 0.13, 0.01},      {0, -0.40, -0.03},
                             {0, -0.40, -0.03},  {0, 0.06, 0.02},      {0.01, -0.06, 0.12},  {-0.01, -0.06, 0.12},
                             {0, 0.21, -0.02},   {0.07, 0.12, 0.0},    {-0.07, 0.12, 0.0},   {0, 0.09, 0.05},
                             {0.12, 0.02, -0.01}, {-0.12, 0.02, -0.01}, {0.02, -0.26, -0.01}, {-0.02, -0.26, -0.01},
                             {0, -0.25, 0.02},   {0, -0.25, 0.02}};
  Matrix<double> j(frames, 66);
  const double pi = 3.14159265358979323846;
  for (Index t = 0; t < frames; ++t) {
    const double u = static_cast<double>(t) / static_cast<double>(frames - 1);
    const double yaw = 2.5 * pi * u, phase = 8 * pi * u;
    std::array<Eigen::Matrix3d, 22> local;
    for (auto& m : local) m.setIdentity();
    auto rx = [](double a) { return Eigen::AngleAxisd(a, Eigen::Vector3d::UnitX()).toRotationMatrix(); };
    auto ry = [](double a) { return Eigen::AngleAxisd(a, Eigen::Vector3d::UnitY()).toRotationMatrix(); };
    auto rz = [](double a) { return Eigen::AngleAxisd(a, Eigen::Vector3d::UnitZ()).toRotationMatrix(); };
    local[0] = ry(yaw) * rx(0.08) * rz(0.03 * std::sin(phase));
    local[1] = rx(-0.45 * std::sin(phase));
    local[2] = rx(0.45 * std::sin(phase));
    local[4] = rx(0.35 + 0.35 * std::sin(phase + 1));
    local[5] = rx(0.35 - 0.35 * std::sin(phase + 1));
    local[3] = ry(0.1 * std::sin(phase));
    local[9] = ry(-0.15 * std::sin(phase)) * rz(0.05);
    local[12] = rx(0.2);
    local[16] = rz(0.3) * rx(0.4 * std::sin(phase));
    local[17] = rz(-0.3) * rx(-0.4 * std::sin(phase));
    local[18] = rx(-0.5 - 0.2 * std::sin(phase));
    local[19] = rx(-0.5 + 0.2 * std::sin(phase));
    std::array<Eigen::Matrix3d, 22> g;
    std::array<Eigen::Vector3d, 22> p;
    for (int k = 0; k < 22; ++k) {
      const int par = kParents[static_cast<size_t>(k)];
      if (par < 0) {
        g[0] = local[0];
        p[0] = Eigen::Vector3d(2.0 * std::sin(yaw), 0.92 + 0.02 * std::sin(2 * phase), 2.0 * std::cos(yaw));
      } else {
        p[static_cast<size_t>(k)] = p[static_cast<size_t>(par)] + g[static_cast<size_t>(par)] * Eigen::Vector3d(off[k][0], off[k][1], off[k][2]);
        g[static_cast<size_t>(k)] = g[static_cast<size_t>(par)] * local[static_cast<size_t>(k)];
      }
      j.block<1, 3>(t, 3 * k) = p[static_cast<size_t>(k)].transpose();
    }
  }
  return j;
}

// Imports each BVH with Blender (tests/blender/import_bvh.py, one Blender start for all) and returns, per file,
// the largest |Blender's joint position - our FK| and the largest coordinate (BVH units). Every bone Blender
// made must be a joint of the file and every joint a bone.
struct BlenderGap {
  double worst = 0, extent = 0;
};
// Runs tests/blender/SCRIPT in a background Blender with ARGS (already quoted); its output goes to dir/blender.log
// and is shown if it fails.
void run_blender(const std::string& script, const std::string& args, const fs::path& dir) {
  const fs::path file = fs::path(FCM_TEST_FIXTURES_DIR).parent_path().parent_path() / "blender" / script;
  REQUIRE(fs::exists(file));
  const std::string cmd = "blender -b --factory-startup --python-exit-code 1 --python '" + file.string() + "' --" + args +
                          " > '" + (dir / "blender.log").string() + "' 2>&1";
  const int rc = std::system(cmd.c_str());
  std::ifstream logf(dir / "blender.log");
  const std::string log((std::istreambuf_iterator<char>(logf)), std::istreambuf_iterator<char>());
  INFO("blender output:\n" << log);
  REQUIRE(rc == 0);
}

std::vector<BlenderGap> blender_vs_our_fk(const fs::path& dir, const std::vector<std::pair<std::string, fs::path>>& inputs) {
  std::string args;
  for (size_t k = 0; k < inputs.size(); ++k)
    args += " '" + inputs[k].second.string() + "' '" + (dir / ("blender" + std::to_string(k) + ".npy")).string() + "'";
  run_blender("import_bvh.py", args, dir);
  std::vector<BlenderGap> gaps;
  for (size_t k = 0; k < inputs.size(); ++k) {
    INFO(inputs[k].first);
    const fs::path out = dir / ("blender" + std::to_string(k) + ".npy");
    const auto a = fcm::load_npy<double>(out);
    std::ifstream names_file(out.string() + ".names.txt");
    std::vector<std::string> names;
    for (std::string n; std::getline(names_file, n);)
      if (!n.empty()) names.push_back(n);
    const Bvh b = read_bvh(inputs[k].second);
    const Matrix<double> ours = forward_kinematics(b);
    const Index nb = static_cast<Index>(names.size());
    REQUIRE(a.shape == std::vector<Index>{b.frames(), nb, 3});
    REQUIRE(names.size() == b.joints.size());
    BlenderGap g;
    for (Index n = 0; n < nb; ++n) {
      const int idx = b.find(names[static_cast<size_t>(n)]);
      REQUIRE(idx >= 0);
      for (Index f = 0; f < b.frames(); ++f)
        for (int x = 0; x < 3; ++x) {
          g.worst = std::max(g.worst, std::abs(a.data[static_cast<size_t>((f * nb + n) * 3 + x)] - ours(f, 3 * idx + x)));
          g.extent = std::max(g.extent, std::abs(ours(f, 3 * idx + x)));
        }
    }
    report("blender import of " + inputs[k].first + ": max |blender - ours| = " + fmt(g.worst) + " (BVH units; coordinates up to " +
           fmt(g.extent) + ")");
    gaps.push_back(g);
  }
  return gaps;
}

bool blender_missing() { return std::system("command -v blender > /dev/null 2>&1") != 0; }

}  // namespace


TEST_CASE("Export: a synthetic walk in a circle turning 450 degrees round-trips and keeps a continuous yaw", "[bvh][export]") {
  const Matrix<double> j = circle_walk(100);
  for (const char* order : {"YXZ", "ZXY"}) {
    INFO(order);
    ExportOptions opt;
    opt.root_order = order;
    Bvh parsed;
    const double err = (round_trip(j, opt, &parsed) - j).cwiseAbs().maxCoeff();
    report(std::string("export round trip synthetic 450-degree circle walk (root ") + order + "): max error " + fmt(err) + " m");
    CHECK(err < 1e-3);
    CHECK(err < 1e-5);
    // Every angle channel of every joint moves by less than 30 degrees per frame (no 360-degree wraps).
    double worst_step = 0;
    for (Index t = 1; t < parsed.frames(); ++t)
      for (size_t k = 0; k < parsed.joints.size(); ++k)
        for (size_t c = 0; c < parsed.joints[k].channels.size(); ++c)
          if (is_rotation(parsed.joints[k].channels[c])) {
            const Index col = parsed.joints[k].first_channel + static_cast<Index>(c);
            worst_step = std::max(worst_step, std::abs(parsed.motion(t, col) - parsed.motion(t - 1, col)));
          }
    CHECK(worst_step < 30.0);
    if (std::string(order) == "YXZ") {
      // The root's yaw channel is the turn plus a constant: it runs through 450 degrees without a jump.
      const Index yaw = parsed.joints[0].first_channel + 3;
      CHECK(std::abs(parsed.motion(parsed.frames() - 1, yaw) - parsed.motion(0, yaw)) == Approx(450.0).margin(1e-3));
    }
  }
  // Median and first-frame rest lengths agree on a rigid body.
  ExportOptions first;
  first.rest = RestLengths::first_frame;
  CHECK((round_trip(j, first) - j).cwiseAbs().maxCoeff() < 1e-5);
}

TEST_CASE("Export rejects bad input and writes nothing", "[bvh][export]") {
  TempDir dir;
  const Matrix<double> j = circle_walk(5);
  CHECK_THROWS_AS(smpl22_to_bvh(Matrix<double>(5, 65)), fcm::ShapeError);
  CHECK_THROWS_AS(smpl22_to_bvh(Matrix<double>(0, 66)), fcm::ShapeError);
  Matrix<double> nan = j;
  nan(3, 7) = std::nan("");
  CHECK_THROWS_WITH(smpl22_to_bvh(nan), Contains("non-finite joint coordinate at frame 3, joint 2"));
  ExportOptions bad;
  bad.joint_order = "XXY";
  CHECK_THROWS_WITH(smpl22_to_bvh(j, bad), Contains("joint_order: expected a permutation of \"XYZ\", got \"XXY\""));
  bad = ExportOptions{};
  bad.fps = 0;
  CHECK_THROWS_AS(smpl22_to_bvh(j, bad), fcm::ConfigError);
  CHECK_THROWS_AS(write_smpl22_bvh(dir / "x.bvh", nan), fcm::ShapeError);
  CHECK(dir.entry_count() == 0);
  write_smpl22_bvh(dir / "x.bvh", j);
  CHECK(read_bvh(dir / "x.bvh").frames() == 5);
  CHECK(dir.entry_count() == 1);
}

// Blender is an optional peer (Debian package `blender`, ~190 MB with blender-data). Without it this case
// reports "SKIPPED: blender is not installed" (a Catch2 WARN) and returns; ctest can list it as skipped with
// SKIP_REGULAR_EXPRESSION "SKIPPED: blender is not installed". One Blender run imports three files:
//   * our export of the synthetic circle walk (root 6 channels, the rest 3 rotations),
//   * our exact-mode export of golden joints (position channels on every joint),
//   * a Bandai BVH as shipped (6 channels on every joint, Hips' OFFSET overridden by its channels),
// so it checks both the exporter and our FK's reading of position channels against an independent reader.
TEST_CASE("Blender's BVH importer places every joint where our FK does (SKIPPED when blender is not installed)", "[bvh][blender]") {
  if (blender_missing()) {
    WARN("SKIPPED: blender is not installed (Debian package 'blender'); tests/blender/import_bvh.py was not run");
    return;
  }
  TempDir dir;
  ExportOptions exact;
  exact.bone_translations = true;
  write_smpl22_bvh(dir / "circle.bvh", circle_walk(40));
  write_smpl22_bvh(dir / "golden_exact.bvh", golden_joints("dataset-1_walk-back_normal_001"), exact);
  const std::vector<std::pair<std::string, fs::path>> inputs = {
      {"our export of a synthetic circle walk", dir / "circle.bvh"},
      {"our exact-mode export of golden joints", dir / "golden_exact.bvh"},
      {"a Bandai BVH as shipped", bandai_bvh("dataset-1_run_normal_001")}};
  const std::vector<BlenderGap> gaps = blender_vs_our_fk(dir.path, inputs);
  for (size_t k = 0; k < inputs.size(); ++k) {
    INFO(inputs[k].first);
    CHECK(gaps[k].worst < 1e-6 * std::max(1.0, gaps[k].extent) * 10);  // Blender works in float32
  }
}

// ---- retargeting (fcm/motion/retarget.hpp) ----------------------------------------------------------------

namespace {

// The largest distance between the same joints of two animated copies of one rig ([F, 3J] FK each, first
// `frames` frames), over the joints listed.
double max_joint_gap(const Matrix<double>& a, const Matrix<double>& b, const std::vector<int>& joints, Index frames) {
  double worst = 0;
  for (int j : joints)
    for (Index f = 0; f < frames; ++f) worst = std::max(worst, (at(a, f, j) - at(b, f, j)).norm());
  return worst;
}

std::vector<int> mapped_joints(const RigMap& m) {
  std::vector<int> out;
  for (int t : m.joint)
    if (t >= 0) out.push_back(t);
  return out;
}

// The Bandai rig with its joints renamed (a name missing from `names` is kept).
Bvh renamed(Bvh b, const std::vector<std::pair<std::string, std::string>>& names) {
  for (auto& j : b.joints)
    for (const auto& [from, to] : names)
      if (j.name == from) j.name = to;
  return b;
}

const std::vector<std::pair<std::string, std::string>> kBandaiToMixamo = {
    {"Hips", "mixamorig:Hips"},           {"Spine", "mixamorig:Spine"},           {"Chest", "mixamorig:Spine1"},
    {"Neck", "mixamorig:Neck"},           {"Head", "mixamorig:Head"},             {"Shoulder_L", "mixamorig:LeftShoulder"},
    {"UpperArm_L", "mixamorig:LeftArm"},  {"LowerArm_L", "mixamorig:LeftForeArm"}, {"Hand_L", "mixamorig:LeftHand"},
    {"Shoulder_R", "mixamorig:RightShoulder"}, {"UpperArm_R", "mixamorig:RightArm"}, {"LowerArm_R", "mixamorig:RightForeArm"},
    {"Hand_R", "mixamorig:RightHand"},    {"UpperLeg_L", "mixamorig:LeftUpLeg"},  {"LowerLeg_L", "mixamorig:LeftLeg"},
    {"Foot_L", "mixamorig:LeftFoot"},     {"Toes_L", "mixamorig:LeftToeBase"},    {"UpperLeg_R", "mixamorig:RightUpLeg"},
    {"LowerLeg_R", "mixamorig:RightLeg"}, {"Foot_R", "mixamorig:RightFoot"},      {"Toes_R", "mixamorig:RightToeBase"},
    {"joint_Root", "mixamorig:Root"}};
const std::vector<std::pair<std::string, std::string>> kBandaiToUnreal = {
    {"Hips", "pelvis"},        {"Spine", "spine_01"},     {"Chest", "spine_03"},    {"Neck", "neck_01"},
    {"Head", "head"},          {"Shoulder_L", "clavicle_l"}, {"UpperArm_L", "upperarm_l"}, {"LowerArm_L", "lowerarm_l"},
    {"Hand_L", "hand_l"},      {"Shoulder_R", "clavicle_r"}, {"UpperArm_R", "upperarm_r"}, {"LowerArm_R", "lowerarm_r"},
    {"Hand_R", "hand_r"},      {"UpperLeg_L", "thigh_l"}, {"LowerLeg_L", "calf_l"},   {"Foot_L", "foot_l"},
    {"Toes_L", "ball_l"},      {"UpperLeg_R", "thigh_r"}, {"LowerLeg_R", "calf_r"},   {"Foot_R", "foot_r"},
    {"Toes_R", "ball_r"},      {"joint_Root", "root"}};

// The Bandai clip as SMPL-22 joints at its own rate (exact positions of its joints) and at 20 fps.
ImportedMotion bandai_smpl22(const std::string& clip, double fps) {
  ImportOptions io;
  io.target_fps = fps;
  return read_bvh_smpl22(bandai_bvh(clip), bandai_joint_map(), io);
}

}  // namespace

TEST_CASE("auto_rig_map finds the presets' joints on the Bandai rig, both CMU namings and our SMPL-22 export", "[bvh][retarget]") {
  const fs::path cmu = fcm::test::data_dir() / "cmu" / "bvh";
  const std::vector<std::pair<fs::path, std::string>> rigs = {{bandai_bvh("dataset-1_walk_normal_001"), "bandai"},
                                                              {bandai_bvh("dataset-2_walk_active_024"), "bandai"},
                                                              {cmu / "01_01.bvh", "cmu"},
                                                              {cmu / "131_02.bvh", "cmu"}};
  for (const auto& [file, preset] : rigs) {
    INFO(file.string());
    const Bvh rig = read_bvh(file);
    const RigMap a = auto_rig_map(rig), p = rig_map_preset(rig, preset, file.string());
    INFO("auto: " << describe_rig_map(rig, a) << "\npreset: " << describe_rig_map(rig, p));
    CHECK(a.joint == p.joint);
    CHECK_NOTHROW(check_rig_map(rig, a, file.string()));
  }
  const Bvh ours = smpl22_to_bvh(golden_joints("dataset-1_walk-back_normal_001"));
  const RigMap a = auto_rig_map(ours);
  for (int j = 0; j < kNumJoints; ++j) CHECK(a.joint[static_cast<size_t>(j)] == ours.find(kJointNames[static_cast<size_t>(j)]));
  CHECK(a.joint == rig_map_preset(ours, "smpl22").joint);
}

TEST_CASE("Rigs with Mixamo-style and Unreal-style names (the Bandai rig renamed) are recognised without a map", "[bvh][retarget]") {
  const Bvh bandai = read_bvh(bandai_bvh("dataset-2_walk-turn-right_masculine_007"));
  const RigMap reference = rig_map_preset(bandai, "bandai");
  const ImportedMotion m = bandai_smpl22("dataset-2_walk-turn-right_masculine_007", kFps);
  const Bvh expected = retarget(m.joints, bandai, reference).bvh;
  for (const auto& names : {kBandaiToMixamo, kBandaiToUnreal}) {
    const Bvh rig = renamed(bandai, names);
    INFO(rig.joints[1].name);
    const RigMap a = auto_rig_map(rig);
    INFO(describe_rig_map(rig, a));
    CHECK(a.joint == reference.joint);
    const RetargetResult r = retarget(m.joints, rig, a);
    CHECK(r.bvh.motion == expected.motion);
  }
}

TEST_CASE("Round trip Bandai BVH -> SMPL-22 -> the Bandai rig puts every joint where the clip has it", "[bvh][retarget]") {
  for (const std::string clip : {"dataset-2_walk-turn-right_masculine_007", "dataset-1_run_normal_001", "dataset-2_raise-up-both-hands_elderly_006"}) {
    INFO(clip);
    const Bvh rig = read_bvh(bandai_bvh(clip));
    const RigMap map = rig_map_preset(rig, "bandai");
    // At the clip's own 30 fps the SMPL joints are the rig's joints: exact.
    const ImportedMotion own = bandai_smpl22(clip, 0);
    RetargetOptions opt;
    opt.source_fps = own.fps;
    const RetargetResult r = retarget(own.joints, rig, map, opt);
    REQUIRE(r.fps == Approx(30.0));
    REQUIRE(r.bvh.frames() == rig.frames());
    CHECK(r.scale == Approx(100.0).epsilon(1e-9));  // centimetres per metre, from the leg lengths alone
    const Matrix<double> original = forward_kinematics(rig), ours = forward_kinematics(r.bvh);
    const double exact = max_joint_gap(original, ours, mapped_joints(map), rig.frames());
    report("retarget round trip " + clip + " at 30 fps: max joint gap " + fmt(exact) + " cm");
    CHECK(exact < 1e-6);
    // Through the model's 20 fps: the interpolated frames' bones are shorter than the rig's (chords of the
    // bones' arcs), so a joint lands off by the shortening of the bones above it; the bound is measured.
    const ImportedMotion at20 = bandai_smpl22(clip, kFps);
    RetargetOptions o20;
    o20.fps = kFps;
    const RetargetResult r20 = retarget(at20.joints, rig, map, o20);
    REQUIRE(r20.bvh.frames() == at20.joints.rows());
    ImportOptions keep;
    keep.target_fps = 0;
    const ImportedMotion back = import_smpl22(r20.bvh, bandai_joint_map(), keep);
    const double gap20 = (back.joints - at20.joints).rowwise().lpNorm<Eigen::Infinity>().maxCoeff();
    report("retarget round trip " + clip + " through 20 fps: max joint coordinate gap " + fmt(gap20) + " m");
    CHECK(gap20 < 0.01);
  }
}

TEST_CASE("Onto the CMU rig: every limb bone points as the source's, the root path scales by the legs, the feet stand on the floor", "[bvh][retarget][cmu]") {
  const std::string clip = "dataset-2_walk-turn-right_masculine_007";
  const ImportedMotion m = bandai_smpl22(clip, kFps);
  for (const char* cmu_file : {"01_01.bvh", "131_02.bvh"}) {
    INFO(cmu_file);
    const fs::path file = fcm::test::data_dir() / "cmu" / "bvh" / cmu_file;
    const Bvh cmu = read_bvh(file);
    RetargetOptions opt;
    opt.fps = kFps;  // compare frame by frame (the template's own rate, 120 fps, is checked below)
    opt.plant_feet = false;  // the path exactly s times the source's (planted feet: below)
    const RetargetResult r = retarget(m.joints, cmu, auto_rig_map(cmu), opt, file.string());
    const ImportedMotion back = import_smpl22(r.bvh, cmu_joint_map(), ImportOptions{0, {}}, file.string());
    REQUIRE(back.joints.rows() == m.joints.rows());
    // Bones of a chain (one mapped child) are copied direction by direction; the bones out of the pelvis and
    // the chest are fitted jointly to the rig's own pelvis and rib cage, which differ between the two rigs.
    double worst_deg = 0;
    for (int j : {4, 5, 7, 8, 10, 11, 15, 18, 19, 20, 21})
      for (Index f = 0; f < m.joints.rows(); ++f) {
        const int p = kParents[static_cast<size_t>(j)];
        const Eigen::Vector3d u = at(back.joints, f, j) - at(back.joints, f, p), v = at(m.joints, f, j) - at(m.joints, f, p);
        worst_deg = std::max(worst_deg, std::acos(std::clamp(u.normalized().dot(v.normalized()), -1.0, 1.0)) * 180 / 3.14159265358979);
      }
    report(std::string("retarget Bandai walk onto CMU ") + cmu_file + ": limb bones within " + fmt(worst_deg) + " degrees, scale " +
           fmt(r.scale) + " units/m");
    CHECK(worst_deg < 1e-3);
    // The pelvis path is the source's times the leg ratio (in metres: ratio of the two rigs' legs).
    const double ratio = r.scale * cmu_joint_map().unit_scale;
    double path_gap = 0;
    for (Index f = 0; f < m.joints.rows(); ++f) {
      const Eigen::Vector3d a = at(back.joints, f, 0), b = ratio * at(m.joints, f, 0);
      path_gap = std::max(path_gap, std::hypot(a.x() - b.x(), a.z() - b.z()));
    }
    CHECK(path_gap < 1e-6);
    CHECK(ratio > 0.8);
    CHECK(ratio < 1.1);
    // Feet on the floor: the lowest toe or ankle over the clip is the source's lowest times the ratio.
    double low_src = 1e9, low_tgt = 1e9;
    for (Index f = 0; f < m.joints.rows(); ++f)
      for (int j : {7, 8, 10, 11}) {
        low_src = std::min(low_src, m.joints(f, 3 * j + 1));
        low_tgt = std::min(low_tgt, back.joints(f, 3 * j + 1));
      }
    CHECK(low_tgt == Approx(ratio * low_src).margin(1e-9));
    // Facing: the body turns as the source's (the facing yaw within a few degrees over the whole turn).
    double worst_yaw = 0;
    for (Index f = 0; f < m.joints.rows(); ++f) {
      const double d = std::remainder(facing_yaw(back.joints, f) - facing_yaw(m.joints, f), 2 * 3.14159265358979);
      worst_yaw = std::max(worst_yaw, std::abs(d) * 180 / 3.14159265358979);
    }
    report(std::string("retarget onto CMU ") + cmu_file + ": facing within " + fmt(worst_yaw) + " degrees of the source's");
    CHECK(worst_yaw < 10.0);
    // Planted feet: where the source's toe is low and slow, the target's toe moves as the source's (scaled);
    // without the correction it drifts about twice as fast.
    auto planted_speed = [&](const Matrix<double>& j) {
      double sum = 0;
      int n = 0;
      double low = 1e9;
      for (Index f = 0; f < m.joints.rows(); ++f) low = std::min({low, m.joints(f, 31), m.joints(f, 34)});
      for (Index f = 1; f < m.joints.rows(); ++f)
        for (int t : {10, 11}) {
          auto step = [&](const Matrix<double>& x) { return std::hypot(x(f, 3 * t) - x(f - 1, 3 * t), x(f, 3 * t + 2) - x(f - 1, 3 * t + 2)); };
          if (m.joints(f, 3 * t + 1) < low + 0.05 && m.joints(f - 1, 3 * t + 1) < low + 0.05 && step(m.joints) * kFps < 0.25) {
            sum += step(j);
            ++n;
          }
        }
      return sum / n;
    };
    RetargetOptions planted;
    planted.fps = kFps;
    const ImportedMotion fixed = import_smpl22(retarget(m.joints, cmu, auto_rig_map(cmu), planted).bvh, cmu_joint_map(), ImportOptions{0, {}});
    const double src_speed = planted_speed(m.joints), drift = planted_speed(back.joints), kept = planted_speed(fixed.joints);
    report(std::string("retarget onto CMU ") + cmu_file + ": planted toes move " + fmt(100 * src_speed) + " cm/frame in the source, " +
           fmt(100 * drift) + " on the rig with the scaled path alone, " + fmt(100 * kept) + " with plant_feet");
    CHECK(kept < 1.2 * ratio * src_speed);
    CHECK(drift > 1.5 * kept);
    // At the template's own rate.
    const RetargetResult own = retarget(m.joints, cmu, auto_rig_map(cmu), RetargetOptions{}, file.string());
    CHECK(own.fps == Approx(120.0));
    CHECK(own.bvh.frames() == resampled_frames(m.joints.rows(), kFps, 120.0));
  }
}

TEST_CASE("Retargeted Bandai -> CMU -> Bandai keeps the limbs' directions and the path", "[bvh][retarget][cmu]") {
  const std::string clip = "dataset-1_walk_normal_001";
  const Bvh bandai = read_bvh(bandai_bvh(clip));
  const Bvh cmu = read_bvh(fcm::test::data_dir() / "cmu" / "bvh" / "01_01.bvh");
  const ImportedMotion m = bandai_smpl22(clip, kFps);
  RetargetOptions opt;
  opt.fps = kFps;
  const RetargetResult on_cmu = retarget(m.joints, cmu, auto_rig_map(cmu), opt);
  const ImportedMotion cmu_joints = import_smpl22(on_cmu.bvh, cmu_joint_map(), ImportOptions{0, {}});
  const RetargetResult home = retarget(cmu_joints.joints, bandai, auto_rig_map(bandai), opt);
  const ImportedMotion again = import_smpl22(home.bvh, bandai_joint_map(), ImportOptions{0, {}});
  // The chains' directions are copied twice, so the limb bones point as the clip's; the pelvis returns to
  // within the two rigs' different pelvis-to-ankle geometry (measured).
  double limbs = 0, path = 0;
  for (Index f = 0; f < m.joints.rows(); ++f) {
    for (int j : {4, 5, 7, 8, 10, 11, 18, 19, 20, 21}) {
      const int p = kParents[static_cast<size_t>(j)];
      const Eigen::Vector3d u = at(again.joints, f, j) - at(again.joints, f, p), v = at(m.joints, f, j) - at(m.joints, f, p);
      limbs = std::max(limbs, std::acos(std::clamp(u.normalized().dot(v.normalized()), -1.0, 1.0)) * 180 / 3.14159265358979);
    }
    path = std::max(path, (at(again.joints, f, 0) - at(m.joints, f, 0)).norm());
  }
  report("retarget Bandai -> CMU -> Bandai: limb bones within " + fmt(limbs) + " degrees, pelvis within " + fmt(path) + " m");
  CHECK(limbs < 1e-3);
  CHECK(path < 0.02);
}

TEST_CASE("The target's rest pose does not matter: a T-pose and an A-pose rig give the same joint positions", "[bvh][retarget]") {
  const Matrix<double> j = golden_joints("dataset-1_walk-back_normal_001");
  const Bvh tpose = smpl22_to_bvh(j);
  Bvh apose = tpose;
  // Lower both arms by 45 degrees in the rest pose: the elbows' and wrists' offsets turned about the forward axis.
  for (const auto& [name, angle] : {std::pair<std::string, double>{"left_elbow", -0.785398}, {"left_wrist", -0.785398},
                                    {"right_elbow", 0.785398}, {"right_wrist", 0.785398}}) {
    BvhJoint& b = apose.joints[static_cast<size_t>(apose.find(name))];
    const Eigen::Matrix3d r = Eigen::AngleAxisd(angle, Eigen::Vector3d::UnitZ()).toRotationMatrix();
    b.offset = r * b.offset;
    if (b.end_site) b.end_site = r * *b.end_site;
  }
  const RigMap map = auto_rig_map(tpose);
  CHECK(auto_rig_map(apose).joint == map.joint);
  for (int reference : {0, -1}) {  // from the template's first frame, and from its zero rotations (T vs A)
    INFO("reference frame " << reference);
    RetargetOptions opt;
    opt.reference_frame = reference;
    const RetargetResult a = retarget(j, tpose, map, opt), b = retarget(j, apose, map, opt);
    const double gap = max_joint_gap(forward_kinematics(a.bvh), forward_kinematics(b.bvh), mapped_joints(map), a.bvh.frames());
    CHECK(gap < 1e-9);
  }
  const RetargetResult a = retarget(j, tpose, map), b = retarget(j, apose, map);
  // ... while their elbow channels differ (the A-pose rig's arm turns 45 degrees less).
  const Index col = tpose.joints[static_cast<size_t>(tpose.find("left_shoulder"))].first_channel;
  CHECK((a.bvh.motion.col(col) - b.bvh.motion.col(col)).cwiseAbs().maxCoeff() > 1.0);
}

TEST_CASE("A turn past 180 degrees retargets onto the Bandai and CMU rigs with continuous rotations and channels", "[bvh][retarget]") {
  const Matrix<double> j = circle_walk(120);
  const std::vector<std::pair<std::string, Bvh>> rigs = {{"bandai", read_bvh(bandai_bvh("dataset-1_walk_normal_001"))},
                                                         {"cmu", read_bvh(fcm::test::data_dir() / "cmu" / "bvh" / "01_01.bvh")}};
  for (const auto& [what, rig] : rigs) {
    for (bool keep : {false, true}) {
      INFO(what << (keep ? ", the template's channel orders kept" : ""));
      RetargetOptions opt;
      opt.fps = kFps;
      opt.keep_channel_orders = keep;
      const RetargetResult r = retarget(j, rig, auto_rig_map(rig), opt);
      // No flips: every joint's local rotation changes by little from frame to frame (geodesic angle).
      double worst_turn = 0, worst_step = 0;
      std::string where;
      for (Index t = 1; t < r.bvh.frames(); ++t)
        for (size_t k = 0; k < r.bvh.joints.size(); ++k) {
          const Eigen::Matrix3d a = local_transform(r.bvh, static_cast<int>(k), t - 1).first;
          const Eigen::Matrix3d b = local_transform(r.bvh, static_cast<int>(k), t).first;
          worst_turn = std::max(worst_turn, Eigen::AngleAxisd(a.transpose() * b).angle() * 180 / 3.14159265358979);
          const BvhJoint& bj = r.bvh.joints[k];
          for (size_t c = 0; c < bj.channels.size(); ++c)
            if (is_rotation(bj.channels[c])) {
              const Index col = bj.first_channel + static_cast<Index>(c);
              const double step = std::abs(r.bvh.motion(t, col) - r.bvh.motion(t - 1, col));
              if (step > worst_step) {
                worst_step = step;
                where = bj.name + " " + channel_name(bj.channels[c]) + " frame " + std::to_string(t);
              }
            }
        }
      INFO("largest channel step at " << where);
      report("retarget of the 450-degree circle walk onto " + what + (keep ? " (orders kept)" : " (" + r.reordered + ")") +
             ": largest rotation step " + fmt(worst_turn) + " degrees, largest channel step " + fmt(worst_step) + " degrees");
      CHECK(worst_turn < 20.0);
      if (!keep) {
        CHECK_FALSE(r.reordered.empty());  // both rigs turn the pelvis about the middle axis of their order
        CHECK(worst_step < 30.0);
      }
      // The facing turns through the whole 450 degrees, as the source's.
      const ImportedMotion back = import_smpl22(r.bvh, joint_map_preset(what), ImportOptions{0, {}});
      double turned = 0;
      for (Index t = 1; t < back.joints.rows(); ++t)
        turned += std::remainder(facing_yaw(back.joints, t) - facing_yaw(back.joints, t - 1), 2 * 3.14159265358979);
      CHECK(std::abs(turned) * 180 / 3.14159265358979 == Approx(450.0).margin(5.0));
    }
  }
}

TEST_CASE("Rig maps that cannot carry a body are refused with the joint named, JSON maps with the file and field", "[bvh][retarget]") {
  TempDir dir;
  const Bvh rig = read_bvh(bandai_bvh("dataset-1_walk_normal_001"));
  // A rig whose feet have names nothing recognises: the ankle is named as missing.
  const Bvh odd = renamed(rig, {{"Foot_L", "Pied_G"}, {"Foot_R", "Pied_D"}});
  const RigMap a = auto_rig_map(odd);
  CHECK_THROWS_WITH(check_rig_map(odd, a, "odd.bvh"), Contains("rig 'odd.bvh'") && Contains("no joint for the required left_hip"));
  // A JSON map names them; it may start from the automatic map.
  write_text(dir / "map.json", R"({"base": "auto", "joints": {"Pied_G": "left_ankle", "Pied_D": "right_ankle"}})");
  const RigMap fixed = read_rig_map(dir / "map.json", odd, "odd.bvh");
  CHECK(fixed.joint[7] == odd.find("Pied_G"));
  CHECK_NOTHROW(check_rig_map(odd, fixed));
  CHECK(fixed.joint == rig_map_preset(rig, "bandai").joint);  // the knees and hips found from the named ankles
  write_text(dir / "map2.json", R"({"base": "bandai", "joints": {"Hips": "pelvis"}})");
  CHECK(read_rig_map(dir / "map2.json", rig).joint == rig_map_preset(rig, "bandai").joint);
  const auto json_error = [&](const std::string& text, const std::string& message) {
    INFO(text);
    write_text(dir / "bad.json", text);
    CHECK_THROWS_WITH(read_rig_map(dir / "bad.json", rig, "rig.bvh"), Contains(message) && Contains("bad.json"));
  };
  json_error("{", "not valid JSON");
  json_error(R"({"joints": {"Hips": "pelvis"}, "scale": 2})", "unknown field \"scale\"");
  json_error(R"({"joints": {"Hipz": "pelvis"}})", "joints.\"Hipz\": the rig 'rig.bvh' has no joint of that name");
  json_error(R"({"joints": {"Hips": "hips"}})", "joints.\"Hips\": expected an SMPL joint name (pelvis, left_hip");
  json_error(R"({"base": "mixamo", "joints": {}})", "\"base\": expected auto, bandai, cmu, smpl22 or none, got \"mixamo\"");
  json_error(R"({"joints": ["Hips"]})", "\"joints\" must be an object");
  json_error(R"({"joints": {"Hips": "pelvis", "Spine": "pelvis"}})", "joints.\"Spine\": pelvis is already given to 'Hips'");
  // null unmaps a joint the base mapped.
  write_text(dir / "map3.json", R"({"base": "bandai", "joints": {"Toes_L": null}})");
  CHECK(read_rig_map(dir / "map3.json", rig).joint[10] == -1);
  // Nesting: the left knee under the right hip is refused.
  RigMap swapped = rig_map_preset(rig, "bandai");
  std::swap(swapped.joint[4], swapped.joint[5]);
  CHECK_THROWS_WITH(check_rig_map(rig, swapped), Contains("'LowerLeg_L' (right_knee) hangs below 'UpperLeg_L' (left_hip)"));
  RigMap twice = rig_map_preset(rig, "bandai");
  twice.joint[6] = twice.joint[3];
  CHECK_THROWS_WITH(check_rig_map(rig, twice), Contains("'Spine' stands for both spine1 and spine2"));
  // Bad motion and options.
  const RigMap map = rig_map_preset(rig, "bandai");
  CHECK_THROWS_AS(retarget(Matrix<double>(4, 65), rig, map), fcm::ShapeError);
  Matrix<double> nan = golden_joints("dataset-1_walk-back_normal_001");
  nan(2, 5) = std::nan("");
  CHECK_THROWS_WITH(retarget(nan, rig, map), Contains("non-finite joint coordinate at frame 2, joint 1"));
  RetargetOptions bad;
  bad.axes(0, 0) = 2;
  CHECK_THROWS_WITH(retarget(golden_joints("dataset-1_walk-back_normal_001"), rig, map, bad), Contains("axes must be a rotation"));
}

TEST_CASE("Blender imports every retargeted BVH with its joints where our FK has them (SKIPPED when blender is not installed)", "[bvh][retarget][blender]") {
  if (blender_missing()) {
    WARN("SKIPPED: blender is not installed (Debian package 'blender'); tests/blender/import_bvh.py was not run");
    return;
  }
  TempDir dir;
  const ImportedMotion m = bandai_smpl22("dataset-2_walk-turn-right_masculine_007", kFps);
  std::vector<std::pair<std::string, fs::path>> inputs;
  const fs::path cmu = fcm::test::data_dir() / "cmu" / "bvh";
  const Bvh bandai = read_bvh(bandai_bvh("dataset-1_walk_normal_001"));
  for (const auto& [what, rig] : {std::pair<std::string, Bvh>{"bandai", bandai}, {"cmu_01_01", read_bvh(cmu / "01_01.bvh")},
                                  {"cmu_131_02", read_bvh(cmu / "131_02.bvh")}, {"mixamo_named", renamed(bandai, kBandaiToMixamo)},
                                  {"smpl22", smpl22_to_bvh(m.joints)}}) {
    const fs::path out = dir / (what + ".bvh");
    write_bvh(out, retarget(m.joints, rig, auto_rig_map(rig)).bvh, BvhWriteOptions{6});
    inputs.emplace_back("the walk retargeted onto " + what, out);
  }
  const std::vector<BlenderGap> gaps = blender_vs_our_fk(dir.path, inputs);
  for (size_t k = 0; k < inputs.size(); ++k) {
    INFO(inputs[k].first);
    // Six written decimals and Blender's float32: a few millionths of the coordinates' size.
    CHECK(gaps[k].worst < 1e-5 * std::max(1.0, gaps[k].extent));
  }
}

// ---- glTF 2.0 (fcm/motion/gltf_export.hpp) ------------------------------------------------------------------

namespace {

struct GlbFile {
  nlohmann::json json;
  std::string bin;
};

GlbFile read_glb(const std::string& bytes) {
  auto u32 = [&](size_t at) {
    std::uint32_t v = 0;
    for (int k = 0; k < 4; ++k) v |= static_cast<std::uint32_t>(static_cast<unsigned char>(bytes[at + static_cast<size_t>(k)])) << (8 * k);
    return v;
  };
  REQUIRE(bytes.size() >= 20);
  REQUIRE(u32(0) == 0x46546C67u);
  REQUIRE(u32(4) == 2);
  REQUIRE(u32(8) == bytes.size());
  const size_t jl = u32(12);
  REQUIRE(u32(16) == 0x4E4F534Au);
  GlbFile g;
  g.json = nlohmann::json::parse(bytes.substr(20, jl));
  const size_t b = 20 + jl;
  REQUIRE(u32(b + 4) == 0x004E4942u);
  g.bin = bytes.substr(b + 8, u32(b));
  return g;
}

std::vector<float> accessor_floats(const GlbFile& g, int index) {
  const auto& a = g.json["accessors"][static_cast<size_t>(index)];
  REQUIRE(a["componentType"] == 5126);
  const auto& v = g.json["bufferViews"][a["bufferView"].get<size_t>()];
  std::vector<float> out(v["byteLength"].get<size_t>() / 4);
  std::memcpy(out.data(), g.bin.data() + v["byteOffset"].get<size_t>(), out.size() * 4);
  return out;
}

// World positions of every joint node per key, by glTF's rules (T * R per node, parents first), from the
// file's animation alone: [keys, 3 * nodes].
Matrix<double> gltf_joint_positions(const GlbFile& g, size_t joints) {
  const auto& anim = g.json["animations"][0];
  const std::vector<float> times = accessor_floats(g, anim["samplers"][0]["input"].get<int>());
  const Index nk = static_cast<Index>(times.size());
  std::vector<std::vector<float>> rot(joints), tra(joints);
  for (const auto& ch : anim["channels"]) {
    const size_t node = ch["target"]["node"].get<size_t>();
    const auto& s = anim["samplers"][ch["sampler"].get<size_t>()];
    REQUIRE(s["interpolation"] == "LINEAR");
    (ch["target"]["path"] == "rotation" ? rot : tra)[node] = accessor_floats(g, s["output"].get<int>());
  }
  Matrix<double> out(nk, 3 * static_cast<Index>(joints));
  std::vector<Eigen::Matrix3d> gr(joints);
  std::vector<Eigen::Vector3d> gp(joints);
  for (Index k = 0; k < nk; ++k)
    for (size_t j = 0; j < joints; ++j) {
      const auto& node = g.json["nodes"][j];
      Eigen::Vector3d t(node["translation"][0].get<double>(), node["translation"][1].get<double>(), node["translation"][2].get<double>());
      if (!tra[j].empty()) t = Eigen::Vector3d(tra[j][3 * k], tra[j][3 * k + 1], tra[j][3 * k + 2]).cast<double>();
      REQUIRE(rot[j].size() == static_cast<size_t>(4 * nk));
      const Eigen::Quaterniond q(rot[j][4 * k + 3], rot[j][4 * k], rot[j][4 * k + 1], rot[j][4 * k + 2]);  // stored x, y, z, w
      CHECK(std::abs(q.norm() - 1) < 1e-6);
      int parent = -1;
      for (size_t p = 0; p < joints; ++p)
        if (g.json["nodes"][p].contains("children"))
          for (const auto& c : g.json["nodes"][p]["children"])
            if (c.get<size_t>() == j) parent = static_cast<int>(p);
      if (parent < 0) {
        gp[j] = t;
        gr[j] = q.toRotationMatrix();
      } else {
        gp[j] = gp[static_cast<size_t>(parent)] + gr[static_cast<size_t>(parent)] * t;
        gr[j] = gr[static_cast<size_t>(parent)] * q.toRotationMatrix();
      }
      out.block<1, 3>(k, 3 * static_cast<Index>(j)) = gp[j].transpose();
    }
  return out;
}

// The motions the glTF tests export: (what, skeleton, metres per unit).
std::vector<std::tuple<std::string, Bvh, double>> gltf_cases() {
  const ImportedMotion m = bandai_smpl22("dataset-2_walk-turn-right_masculine_007", kFps);
  const Bvh cmu = read_bvh(fcm::test::data_dir() / "cmu" / "bvh" / "131_02.bvh");
  const Bvh bandai = read_bvh(bandai_bvh("dataset-1_walk_normal_001"));
  const Bvh mixamo = renamed(bandai, kBandaiToMixamo);
  return {{"smpl22", smpl22_to_bvh(m.joints), 1.0},
          {"bandai_as_shipped", bandai, 0.01},
          {"walk_on_cmu", retarget(m.joints, cmu, auto_rig_map(cmu)).bvh, cmu_joint_map().unit_scale},
          {"walk_on_mixamo_named", retarget(m.joints, mixamo, auto_rig_map(mixamo)).bvh, 0.01}};
}

std::string tests_dir() { return fs::path(FCM_TEST_FIXTURES_DIR).parent_path().parent_path().string(); }

}  // namespace

TEST_CASE("glTF export: the file's own nodes, skin and animation put every joint where our FK does", "[gltf]") {
  TempDir dir;
  for (const auto& [what, bvh, unit] : gltf_cases()) {
    INFO(what);
    GltfOptions opt;
    opt.unit = unit;
    const GlbFile g = read_glb(format_glb(bvh, opt));
    const size_t nj = bvh.joints.size();
    REQUIRE(g.json["nodes"].size() == nj + 1);  // the joints and the skinned mesh's node
    for (size_t j = 0; j < nj; ++j) CHECK(g.json["nodes"][j]["name"] == bvh.joints[j].name);
    CHECK(g.json["skins"][0]["joints"].size() == nj);
    const Matrix<double> ours = unit * forward_kinematics(bvh);
    const Matrix<double> theirs = gltf_joint_positions(g, nj);
    REQUIRE(theirs.rows() == bvh.frames());
    const double gap = (ours - theirs).cwiseAbs().maxCoeff();
    report("glTF of " + what + ": joints from the file's animation within " + fmt(gap) + " m of our FK");
    CHECK(gap < 1e-4);  // float32 keys of coordinates up to ~4 m
    // The inverse bind matrices undo the first frame's world transforms.
    const std::vector<float> ibm = accessor_floats(g, g.json["skins"][0]["inverseBindMatrices"].get<int>());
    REQUIRE(ibm.size() == 16 * nj);
    for (size_t j = 0; j < nj; ++j) {
      Eigen::Matrix4d m = Eigen::Map<const Eigen::Matrix4f>(ibm.data() + 16 * j).cast<double>();  // column-major
      const Eigen::Vector3d p = ours.block<1, 3>(0, 3 * static_cast<Index>(j)).transpose();
      CHECK((m * p.homogeneous()).head<3>().norm() < 1e-4);  // the joint maps to its own origin
    }
    // .gltf and .glb hold the same document.
    nlohmann::json text = nlohmann::json::parse(format_gltf(bvh, opt));
    CHECK(text["buffers"][0]["uri"].get<std::string>().rfind("data:application/octet-stream;base64,", 0) == 0);
    text.erase("buffers");
    nlohmann::json bin = g.json;
    bin.erase("buffers");
    CHECK(text == bin);
  }
  // A Latin-1 joint name (not UTF-8) is replaced, not fatal.
  Bvh latin = std::get<1>(gltf_cases()[0]);
  latin.joints[3].name = "h\xe9ros";
  CHECK(read_glb(format_glb(latin)).json["nodes"][3]["name"] == "h\xef\xbf\xbdros");
  // Errors, and nothing half-written.
  const Bvh ours = std::get<1>(gltf_cases()[0]);
  CHECK_THROWS_WITH(write_gltf(dir / "x.fbx", ours), Contains("expected a .gltf or .glb file name"));
  GltfOptions bad;
  bad.unit = 0;
  CHECK_THROWS_AS(write_gltf(dir / "x.glb", ours, bad), fcm::ConfigError);
  CHECK(dir.entry_count() == 0);
  write_gltf(dir / "x.GLB", ours);
  CHECK(read_glb(fcm::read_file_bytes(dir / "x.GLB")).json["asset"]["version"] == "2.0");
}

TEST_CASE("The Khronos glTF validator finds no error in our .gltf and .glb files (SKIPPED when it is not installed)", "[gltf][validator]") {
  const std::string script = tests_dir() + "/gltf/validate.mjs";
  if (std::system("command -v node > /dev/null 2>&1") != 0 || !fs::exists(tests_dir() + "/gltf/node_modules/gltf-validator")) {
    WARN("SKIPPED: the glTF validator is not installed (node and tests/gltf/node_modules: scripts/setup.sh)");
    return;
  }
  TempDir dir;
  std::string cmd = "node '" + script + "'";
  for (const auto& [what, bvh, unit] : gltf_cases()) {
    GltfOptions opt;
    opt.unit = unit;
    write_gltf(dir / (what + ".glb"), bvh, opt);
    write_gltf(dir / (what + ".gltf"), bvh, opt);
    cmd += " '" + (dir / (what + ".glb")).string() + "' '" + (dir / (what + ".gltf")).string() + "'";
  }
  cmd += " > '" + (dir / "validator.log").string() + "' 2>&1";
  const int rc = std::system(cmd.c_str());
  std::ifstream logf(dir / "validator.log");
  const std::string log((std::istreambuf_iterator<char>(logf)), std::istreambuf_iterator<char>());
  report("glTF validator:\n" + log);
  INFO(log);
  CHECK(rc == 0);
  // One line per file, each "0 errors, 0 warnings, ..." (warnings would be things a viewer may get wrong).
  size_t clean = 0;
  for (size_t at = log.find(": 0 errors, 0 warnings, "); at != std::string::npos; at = log.find(": 0 errors, 0 warnings, ", at + 1)) ++clean;
  CHECK(clean == 2 * gltf_cases().size());
}

TEST_CASE("Blender's glTF importer places every joint within 1 mm of our FK (SKIPPED when blender is not installed)", "[gltf][blender]") {
  if (blender_missing()) {
    WARN("SKIPPED: blender is not installed (Debian package 'blender'); tests/blender/import_gltf.py was not run");
    return;
  }
  TempDir dir;
  const auto cases = gltf_cases();
  std::string args;
  for (size_t k = 0; k < cases.size(); ++k) {
    const auto& [what, bvh, unit] = cases[k];
    GltfOptions opt;
    opt.unit = unit;
    const fs::path file = dir / (what + (k % 2 ? ".gltf" : ".glb"));
    write_gltf(file, bvh, opt);
    args += " '" + file.string() + "' " + std::to_string(1.0 / bvh.frame_time) + " '" + (dir / (what + ".npy")).string() + "'";
  }
  run_blender("import_gltf.py", args, dir.path);
  for (const auto& [what, bvh, unit] : cases) {
    INFO(what);
    const fs::path out = dir / (what + ".npy");
    const auto a = fcm::load_npy<double>(out);
    std::ifstream names_file(out.string() + ".names.txt");
    std::vector<std::string> names;
    for (std::string n; std::getline(names_file, n);)
      if (!n.empty()) names.push_back(n);
    REQUIRE(names.size() == bvh.joints.size());
    const Index nb = static_cast<Index>(names.size());
    REQUIRE(a.shape == std::vector<Index>{bvh.frames(), nb, 3});
    const Matrix<double> ours = unit * forward_kinematics(bvh);
    double worst = 0;
    for (Index n = 0; n < nb; ++n) {
      const int idx = bvh.find(names[static_cast<size_t>(n)]);
      REQUIRE(idx >= 0);
      for (Index f = 0; f < bvh.frames(); ++f)
        for (int x = 0; x < 3; ++x)
          worst = std::max(worst, std::abs(a.data[static_cast<size_t>((f * nb + n) * 3 + x)] - ours(f, 3 * idx + x)));
    }
    report("blender glTF import of " + what + ": max |blender - ours| = " + fmt(worst) + " m over " + std::to_string(bvh.frames()) + " frames");
    CHECK(worst < 1e-3);
  }
}

TEST_CASE("A mapped joint with fewer than three rotation channels is kept at rest and reported", "[bvh][retarget]") {
  const Matrix<double> j = golden_joints("dataset-1_walk-back_normal_001");
  Bvh rig = smpl22_to_bvh(j);
  BvhJoint& elbow = rig.joints[static_cast<size_t>(rig.find("left_elbow"))];
  elbow.channels = {BvhChannel::Zrotation};  // a hinge-only elbow
  rig.assign_channel_columns();
  rig.motion = Matrix<double>::Zero(rig.frames(), rig.channel_count());
  const RetargetResult r = retarget(j, rig, auto_rig_map(rig));
  CHECK(r.fixed == std::vector<std::string>{"left_elbow"});
  CHECK(r.unmapped.empty());
  const Index col = rig.joints[static_cast<size_t>(rig.find("left_elbow"))].first_channel;
  CHECK(r.bvh.motion.col(col).cwiseAbs().maxCoeff() == 0.0);
  // Every other joint is still solved: the right arm's bones point as the source's.
  const Matrix<double> fk = forward_kinematics(r.bvh);
  const int re = r.bvh.find("right_elbow"), rw = r.bvh.find("right_wrist");
  double worst = 0;
  for (Index f = 0; f < fk.rows(); ++f) {
    const Eigen::Vector3d u = at(fk, f, rw) - at(fk, f, re), v = at(j, f, 21) - at(j, f, 19);
    worst = std::max(worst, std::acos(std::clamp(u.normalized().dot(v.normalized()), -1.0, 1.0)));
  }
  CHECK(worst < 1e-6);
}

TEST_CASE("A Z-up rig (--up z) gets the Y-up rig's motion turned into its axes, and the same glTF", "[bvh][retarget][gltf]") {
  const Matrix<double> j = golden_joints("dataset-1_walk-back_normal_001");
  const Bvh yup = smpl22_to_bvh(j);
  Eigen::Matrix3d a;  // ours (Y up, +Z forward) -> Z up, -Y forward
  a << 1, 0, 0, 0, 0, -1, 0, 1, 0;
  Bvh zup = yup;
  for (BvhJoint& b : zup.joints) {
    b.offset = a * b.offset;
    if (b.end_site) b.end_site = a * *b.end_site;
  }
  RetargetOptions y, z;
  y.reference_frame = z.reference_frame = -1;  // the rest poses, one the other turned
  z.axes = a;
  const RigMap map = auto_rig_map(yup);
  const RetargetResult ry = retarget(j, yup, map, y), rz = retarget(j, zup, map, z);
  const Matrix<double> py = forward_kinematics(ry.bvh), pz = forward_kinematics(rz.bvh);
  double gap = 0;
  for (Index f = 0; f < py.rows(); ++f)
    for (int k = 0; k < kNumJoints; ++k) gap = std::max(gap, (at(pz, f, k) - a * at(py, f, k)).norm());
  CHECK(gap < 1e-9);
  GltfOptions gy, gz;
  gz.axes = a.transpose();
  const Matrix<double> ky = gltf_joint_positions(read_glb(format_glb(ry.bvh, gy)), yup.joints.size());
  const Matrix<double> kz = gltf_joint_positions(read_glb(format_glb(rz.bvh, gz)), zup.joints.size());
  CHECK((ky - kz).cwiseAbs().maxCoeff() < 1e-5);
}
