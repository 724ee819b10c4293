// BVH (Biovision Hierarchy) motion files: a strict parser for real-world files, the skeleton and its
// channels as data, forward kinematics, and a writer whose output any BVH reader (Blender's included) loads.
//
// The format, as this file reads it:
//
//   HIERARCHY
//   ROOT <name>                      one root; the name is the rest of the line (up to a '{')
//   {
//     OFFSET x y z                   the joint's rest translation in its parent's frame
//     CHANNELS n <channel>...        any of X/Y/Zposition, X/Y/Zrotation, in any order, each at most once
//     JOINT <name> { ... }           children, recursively (CHANNELS must come before them)
//     End Site { OFFSET x y z }      a leaf's tip (at most one per joint)
//   }
//   MOTION
//   Frames: <F>
//   Frame Time: <seconds>
//   <one line per frame: one value per channel, in hierarchy order>
//
// Keywords are matched case-insensitively; CRLF, lone CR, tabs, extra whitespace, blank lines between and
// after frames and a UTF-8 BOM are tolerated. Everything else that is malformed throws fcm::FormatError
// naming the file, the line and what was expected ("BVH 'walk.bvh' line 12: expected '{' after JOINT name
// 'Spine', got 'OFFSET'"), including a frame line with the wrong number of values, a NaN or infinite value,
// an unknown or repeated channel, duplicate joint names and a frame count that disagrees with Frames:.
//
// Forward kinematics (per frame, float64), for joint j with parent p:
//   G_j = G_p * [R_j | t_j],   R_j = R_c1(a1) * R_c2(a2) * ...  (the rotation channels in the order listed,
// i.e. intrinsic rotations; angles in degrees; right-handed elementary matrices, Rz(a) = [[c,-s,0],[s,c,0],
// [0,0,1]]). t_j is the OFFSET, with each position channel REPLACING its component (the Biovision meaning,
// and what Blender and the HumanML3D golden converter do: in Bandai files every joint carries position
// channels equal to its offset, and the Hips' carry the trajectory); `PositionChannels::add_to_offset`
// selects the other reading found in some tools. A joint's position is G_j's translation.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/io/atomic_file.hpp"

#include <Eigen/Core>

#include <array>
#include <charconv>
#include <cmath>
#include <cstdint>
#include <filesystem>
#include <optional>
#include <string>
#include <string_view>
#include <system_error>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI::motion {

enum class BvhChannel : std::uint8_t { Xposition, Yposition, Zposition, Xrotation, Yrotation, Zrotation };

inline constexpr std::array<const char*, 6> kBvhChannelNames = {"Xposition", "Yposition", "Zposition",
                                                                "Xrotation", "Yrotation", "Zrotation"};
inline const char* channel_name(BvhChannel c) { return kBvhChannelNames[static_cast<size_t>(c)]; }
inline bool is_rotation(BvhChannel c) { return c >= BvhChannel::Xrotation; }
inline int channel_axis(BvhChannel c) { return static_cast<int>(c) % 3; }  // 0 = X, 1 = Y, 2 = Z
inline BvhChannel rotation_channel(int axis) { return static_cast<BvhChannel>(3 + axis); }
inline BvhChannel position_channel(int axis) { return static_cast<BvhChannel>(axis); }

struct BvhJoint {
  std::string name;
  int parent = -1;                                  // index into Bvh::joints, -1 for the root
  Eigen::Vector3d offset = Eigen::Vector3d::Zero();
  std::vector<BvhChannel> channels;
  Index first_channel = 0;                          // column of channels[0] in Bvh::motion
  std::optional<Eigen::Vector3d> end_site;          // the End Site's OFFSET, if the joint has one
  int line = 0;                                     // line of its ROOT/JOINT in the source (0: built in code)
};

struct Bvh {
  std::vector<BvhJoint> joints;  // parents before children; the parser yields file (depth-first) order
  double frame_time = 0.0;       // seconds per frame, > 0
  Matrix<double> motion;         // [frames, channels]: row f holds frame f's channel values, file order

  Index frames() const { return motion.rows(); }
  Index channel_count() const {
    Index n = 0;
    for (const auto& j : joints) n += static_cast<Index>(j.channels.size());
    return n;
  }
  int find(std::string_view name) const {
    for (size_t i = 0; i < joints.size(); ++i)
      if (joints[i].name == name) return static_cast<int>(i);
    return -1;
  }
  std::vector<int> children(int j) const {
    std::vector<int> out;
    for (size_t i = 0; i < joints.size(); ++i)
      if (joints[i].parent == j) out.push_back(static_cast<int>(i));
    return out;
  }
  // Sets every first_channel from the channel counts, consecutively in joint order (the file's column
  // order for a depth-first joint order). For skeletons built in code.
  void assign_channel_columns() {
    Index c = 0;
    for (auto& j : joints) {
      j.first_channel = c;
      c += static_cast<Index>(j.channels.size());
    }
  }
  // Throws ShapeError (naming `who`) unless the skeleton and motion are consistent and
  // writable: one root first, parents before children, unique non-empty names without '{', '}' or
  // whitespace other than single inner spaces, no repeated channel, channel columns that tile
  // [0, channel_count) without overlap, motion.cols() == channel_count(), frame_time > 0, all finite.
  void validate(const std::string& who) const;
};

enum class PositionChannels { replace_offset, add_to_offset };

struct FkOptions {
  PositionChannels position_channels = PositionChannels::replace_offset;
  bool end_sites = false;  // append the End Site tips after the joints, in joint order
};

namespace detail {

inline Eigen::Matrix3d axis_rotation_rad(int axis, double rad) {
  const double c = std::cos(rad), s = std::sin(rad);
  Eigen::Matrix3d m;
  if (axis == 0)
    m << 1, 0, 0, 0, c, -s, 0, s, c;
  else if (axis == 1)
    m << c, 0, s, 0, 1, 0, -s, 0, c;
  else
    m << c, -s, 0, s, c, 0, 0, 0, 1;
  return m;
}

inline constexpr double kDegToRad = 3.14159265358979323846 / 180.0;

inline bool ascii_iequal(std::string_view a, std::string_view b) {
  if (a.size() != b.size()) return false;
  for (size_t i = 0; i < a.size(); ++i) {
    char x = a[i], y = b[i];
    if (x >= 'A' && x <= 'Z') x = static_cast<char>(x - 'A' + 'a');
    if (y >= 'A' && y <= 'Z') y = static_cast<char>(y - 'A' + 'a');
    if (x != y) return false;
  }
  return true;
}

inline bool is_bvh_space(char c) { return c == ' ' || c == '\t' || c == '\r' || c == '\v' || c == '\f'; }

// What a joint name may be, in the parser and the writer alike: what one is written can be read back.
inline bool valid_joint_name(const std::string& n) {
  if (n.empty() || n.front() == ' ' || n.back() == ' ') return false;
  for (size_t i = 0; i < n.size(); ++i) {
    const char c = n[i];
    if (c == '{' || c == '}' || (is_bvh_space(c) && c != ' ') || c == '\n') return false;
    if (c == ' ' && i + 1 < n.size() && n[i + 1] == ' ') return false;
  }
  return true;
}

enum class NumberStatus { ok, invalid, nonfinite, out_of_range };

// The whole token must be a number; a leading '+' is accepted (from_chars alone rejects it).
inline NumberStatus parse_number(std::string_view t, double& out) {
  if (!t.empty() && t[0] == '+') t.remove_prefix(1);
  if (t.empty()) return NumberStatus::invalid;
  const auto r = std::from_chars(t.data(), t.data() + t.size(), out, std::chars_format::general);
  if (r.ec == std::errc::result_out_of_range) return NumberStatus::out_of_range;
  if (r.ec != std::errc() || r.ptr != t.data() + t.size()) return NumberStatus::invalid;
  if (!std::isfinite(out)) return NumberStatus::nonfinite;
  return NumberStatus::ok;
}

// Appended piece by piece: GCC 12 at -O3 warns (-Wrestrict, a false positive) on "'" + std::string(t).
inline std::string quote_token(std::string_view t) {
  std::string s;
  s.reserve(t.size() + 2);
  s += '\'';
  s.append(t);
  s += '\'';
  return s;
}

// Lines (LF, CRLF or lone CR terminated) and a token cursor over them. Tokens are maximal runs of
// non-whitespace; the cursor remembers the line of the token it last returned.
class BvhLexer {
 public:
  struct Token {
    std::string_view text;  // empty at end of input
    int line = 0;           // 1-based
    bool eof() const { return text.empty(); }
  };

  BvhLexer(std::string_view text, std::string source) : source_(std::move(source)) {
    if (text.size() >= 3 && text.substr(0, 3) == "\xEF\xBB\xBF") text.remove_prefix(3);
    size_t start = 0;
    for (size_t i = 0; i < text.size(); ++i) {
      if (text[i] == '\n' || text[i] == '\r') {
        lines_.push_back(text.substr(start, i - start));
        if (text[i] == '\r' && i + 1 < text.size() && text[i + 1] == '\n') ++i;
        start = i + 1;
      }
    }
    if (start < text.size()) lines_.push_back(text.substr(start));
  }

  [[noreturn]] void fail(int line, const std::string& what) const {
    throw FormatError("BVH '" + source_ + "' line " + std::to_string(line) + ": " + what);
  }
  [[noreturn]] void fail_at_end(const std::string& what) const {
    throw FormatError("BVH '" + source_ + "' line " + std::to_string(last_line()) + ": unexpected end of file, " + what);
  }
  int last_line() const { return static_cast<int>(lines_.empty() ? 1 : lines_.size()); }

  Token next() {
    skip_to_token();
    if (li_ >= lines_.size()) return {{}, last_line()};
    const std::string_view l = lines_[li_];
    const size_t b = pos_;
    while (pos_ < l.size() && !is_bvh_space(l[pos_])) ++pos_;
    return {l.substr(b, pos_ - b), static_cast<int>(li_ + 1)};
  }
  Token peek() {
    const size_t li = li_, pos = pos_;
    Token t = next();
    li_ = li;
    pos_ = pos;
    return t;
  }
  // The next token only if it is on the line of the previous one.
  std::optional<Token> next_on_line() {
    if (li_ >= lines_.size()) return std::nullopt;
    const std::string_view l = lines_[li_];
    while (pos_ < l.size() && is_bvh_space(l[pos_])) ++pos_;
    if (pos_ >= l.size()) return std::nullopt;
    return next();
  }
  // Moves to the start of the line after the current one; returns the index of that line.
  size_t begin_next_line() {
    if (li_ < lines_.size()) ++li_;
    pos_ = 0;
    return li_;
  }
  const std::vector<std::string_view>& lines() const { return lines_; }
  const std::string& source() const { return source_; }

 private:
  void skip_to_token() {
    while (li_ < lines_.size()) {
      const std::string_view l = lines_[li_];
      while (pos_ < l.size() && is_bvh_space(l[pos_])) ++pos_;
      if (pos_ < l.size()) return;
      ++li_;
      pos_ = 0;
    }
  }

  std::string source_;
  std::vector<std::string_view> lines_;
  size_t li_ = 0, pos_ = 0;
};

class BvhParser {
 public:
  BvhParser(std::string_view text, std::string source) : lex_(text, std::move(source)) {}

  Bvh parse() {
    auto t = lex_.next();
    if (t.eof()) lex_.fail(1, "empty file, expected 'HIERARCHY'");
    if (!ascii_iequal(t.text, "HIERARCHY")) lex_.fail(t.line, "expected 'HIERARCHY' at the start of the file, got " + quote_token(t.text));
    t = lex_.next();
    if (t.eof()) lex_.fail_at_end("expected 'ROOT'");
    if (!ascii_iequal(t.text, "ROOT")) lex_.fail(t.line, "expected 'ROOT' after 'HIERARCHY', got " + quote_token(t.text));
    parse_joint(-1, t.line, "ROOT", 0);
    t = lex_.next();
    if (t.eof()) lex_.fail_at_end("expected 'MOTION' after the hierarchy");
    if (!ascii_iequal(t.text, "MOTION"))
      lex_.fail(t.line, "expected 'MOTION' after the hierarchy (one ROOT per file), got " + quote_token(t.text));
    parse_motion();
    return std::move(bvh_);
  }

 private:
  static constexpr int kMaxDepth = 1000;

  std::string joint_label(int j) const { return "joint '" + bvh_.joints[static_cast<size_t>(j)].name + "'"; }

  Eigen::Vector3d parse_offset(const std::string& whose) {
    Eigen::Vector3d v;
    for (int k = 0; k < 3; ++k) {
      const auto t = lex_.next();
      if (t.eof()) lex_.fail_at_end("expected 3 numbers after OFFSET of " + whose);
      const NumberStatus st = parse_number(t.text, v[k]);
      if (st == NumberStatus::nonfinite)
        lex_.fail(t.line, "non-finite value " + quote_token(t.text) + " in OFFSET of " + whose);
      if (st != NumberStatus::ok)
        lex_.fail(t.line, "expected 3 numbers after OFFSET of " + whose + ", got " + quote_token(t.text));
    }
    return v;
  }

  void parse_channels(int j) {
    const std::string whose = joint_label(j);
    const auto t = lex_.next();
    if (t.eof()) lex_.fail_at_end("expected the channel count after CHANNELS of " + whose);
    int n = -1;
    const auto r = std::from_chars(t.text.data(), t.text.data() + t.text.size(), n);
    if (r.ec != std::errc() || r.ptr != t.text.data() + t.text.size() || n < 0 || n > 6)
      lex_.fail(t.line, "expected a channel count 0..6 after CHANNELS of " + whose + ", got " + quote_token(t.text));
    auto& joint = bvh_.joints[static_cast<size_t>(j)];
    for (int k = 0; k < n; ++k) {
      const auto c = lex_.next();
      if (c.eof()) lex_.fail_at_end("expected " + std::to_string(n) + " channel names after CHANNELS of " + whose);
      int found = -1;
      for (int i = 0; i < 6; ++i)
        if (ascii_iequal(c.text, kBvhChannelNames[static_cast<size_t>(i)])) found = i;
      if (found < 0)
        lex_.fail(c.line, "unknown channel " + quote_token(c.text) + " in " + whose +
                              " (expected Xposition, Yposition, Zposition, Xrotation, Yrotation or Zrotation)");
      const auto ch = static_cast<BvhChannel>(found);
      for (BvhChannel have : joint.channels)
        if (have == ch) lex_.fail(c.line, "channel " + quote_token(c.text) + " listed twice in " + whose);
      joint.channels.push_back(ch);
    }
    joint.first_channel = columns_;
    columns_ += n;
  }

  void parse_end_site(int j, int line) {
    const std::string whose = "the End Site of " + joint_label(j);
    auto& joint = bvh_.joints[static_cast<size_t>(j)];
    if (joint.end_site) lex_.fail(line, joint_label(j) + " has a second End Site (at most one per joint)");
    auto t = lex_.next();
    if (t.eof()) lex_.fail_at_end("expected 'Site' after 'End'");
    if (!ascii_iequal(t.text, "Site")) lex_.fail(t.line, "expected 'Site' after 'End', got " + quote_token(t.text));
    // Some exporters name the End Site ("End Site toe"): skip the rest of that line up to a '{'.
    bool brace = false;
    while (auto more = lex_.next_on_line()) {
      if (more->text == "{") {
        brace = true;
        break;
      }
    }
    if (!brace) {
      t = lex_.next();
      if (t.eof()) lex_.fail_at_end("expected '{' after 'End Site'");
      if (t.text != "{") lex_.fail(t.line, "expected '{' after 'End Site', got " + quote_token(t.text));
    }
    std::optional<Eigen::Vector3d> off;
    for (;;) {
      t = lex_.next();
      if (t.eof()) lex_.fail_at_end(whose + " (line " + std::to_string(line) + ") is not closed with '}'");
      if (ascii_iequal(t.text, "OFFSET")) {
        if (off) lex_.fail(t.line, "second OFFSET in " + whose);
        off = parse_offset(whose);
      } else if (t.text == "}") {
        if (!off) lex_.fail(t.line, whose + " has no OFFSET (expected 'OFFSET x y z' before '}')");
        joint.end_site = *off;
        return;
      } else {
        lex_.fail(t.line, "unexpected " + quote_token(t.text) + " in " + whose + " (expected OFFSET or '}')");
      }
    }
  }

  void parse_joint(int parent, int line, const char* keyword, int depth) {
    if (depth > kMaxDepth) lex_.fail(line, "hierarchy nested deeper than " + std::to_string(kMaxDepth) + " joints");
    // The name is the rest of the line up to a '{' (names with spaces are joined by single spaces).
    std::string name;
    bool brace_on_line = false;
    while (auto t = lex_.next_on_line()) {
      if (t->text == "{") {
        brace_on_line = true;
        break;
      }
      if (!name.empty()) name += ' ';
      name += t->text;
    }
    if (name.empty()) lex_.fail(line, std::string("expected a joint name after ") + keyword);
    if (!valid_joint_name(name))
      lex_.fail(line, "joint name " + quote_token(name) + " contains a brace ('{' or '}' must stand apart, with spaces around)");
    const int existing = bvh_.find(name);
    if (existing >= 0)
      lex_.fail(line, "duplicate joint name " + quote_token(name) + " (first defined at line " +
                          std::to_string(bvh_.joints[static_cast<size_t>(existing)].line) + ")");
    BvhJoint joint;
    joint.name = name;
    joint.parent = parent;
    joint.line = line;
    joint.first_channel = columns_;
    bvh_.joints.push_back(std::move(joint));
    const int j = static_cast<int>(bvh_.joints.size()) - 1;
    if (!brace_on_line) {
      const auto t = lex_.next();
      if (t.eof()) lex_.fail_at_end(std::string("expected '{' after ") + keyword + " name " + quote_token(name));
      if (t.text != "{")
        lex_.fail(t.line, std::string("expected '{' after ") + keyword + " name " + quote_token(name) + ", got " + quote_token(t.text));
    }
    bool have_offset = false, have_channels = false, have_children = false;
    for (;;) {
      const auto t = lex_.next();
      if (t.eof()) lex_.fail_at_end(joint_label(j) + " (line " + std::to_string(line) + ") is not closed with '}'");
      if (ascii_iequal(t.text, "OFFSET")) {
        if (have_offset) lex_.fail(t.line, "second OFFSET in " + joint_label(j));
        bvh_.joints[static_cast<size_t>(j)].offset = parse_offset(joint_label(j));
        have_offset = true;
      } else if (ascii_iequal(t.text, "CHANNELS")) {
        if (have_channels) lex_.fail(t.line, "second CHANNELS in " + joint_label(j));
        if (have_children)
          lex_.fail(t.line, "CHANNELS of " + joint_label(j) + " must come before its child joints (they fix the column order)");
        parse_channels(j);
        have_channels = true;
      } else if (ascii_iequal(t.text, "JOINT")) {
        have_children = true;
        parse_joint(j, t.line, "JOINT", depth + 1);
      } else if (ascii_iequal(t.text, "End")) {
        have_children = true;
        parse_end_site(j, t.line);
      } else if (t.text == "}") {
        if (!have_offset) lex_.fail(t.line, joint_label(j) + " has no OFFSET (expected 'OFFSET x y z' before '}')");
        return;
      } else if (ascii_iequal(t.text, "ROOT")) {
        lex_.fail(t.line, "unexpected 'ROOT' inside " + joint_label(j) + " (one ROOT per file; children are JOINT)");
      } else {
        lex_.fail(t.line, "unexpected " + quote_token(t.text) + " in " + joint_label(j) +
                              " (expected OFFSET, CHANNELS, JOINT, End Site or '}')");
      }
    }
  }

  // "Frames:" or "Frames" ":"; "Frame Time:" or "Frame" "Time" ":", on one line. Returns that line.
  int expect_label(std::string_view want, const std::string& after) {
    const auto t = lex_.next();
    if (t.eof()) lex_.fail_at_end("expected '" + std::string(want) + "' " + after);
    std::string acc(t.text), got(t.text);
    std::string bare;  // want without spaces
    for (char c : want)
      if (c != ' ') bare += c;
    while (acc.size() < bare.size()) {
      const auto more = lex_.next_on_line();
      if (!more) break;
      acc += more->text;
      (got += ' ') += more->text;
    }
    if (!ascii_iequal(acc, bare)) lex_.fail(t.line, "expected '" + std::string(want) + "' " + after + ", got " + quote_token(got));
    return t.line;
  }

  void parse_motion() {
    const int frames_line = expect_label("Frames:", "after 'MOTION'");
    auto t = lex_.next_on_line();
    if (!t) lex_.fail(frames_line, "expected the frame count after 'Frames:'");
    long long frames = -1;
    {
      const auto r = std::from_chars(t->text.data(), t->text.data() + t->text.size(), frames);
      if (r.ec != std::errc() || r.ptr != t->text.data() + t->text.size() || frames < 0)
        lex_.fail(t->line, "expected a non-negative integer frame count after 'Frames:', got " + quote_token(t->text));
    }
    const int time_line = expect_label("Frame Time:", "after the frame count");
    t = lex_.next_on_line();
    if (!t) lex_.fail(time_line, "expected the frame time in seconds after 'Frame Time:'");
    double ft = 0;
    const NumberStatus st = parse_number(t->text, ft);
    if (st != NumberStatus::ok || !(ft > 0))
      lex_.fail(t->line, "expected a positive frame time in seconds after 'Frame Time:', got " + quote_token(t->text));
    bvh_.frame_time = ft;
    if (auto extra = lex_.next_on_line()) lex_.fail(extra->line, "unexpected " + quote_token(extra->text) + " after the frame time");

    const Index cols = columns_;
    const auto& lines = lex_.lines();
    const size_t first_frame_line = lex_.begin_next_line();
    auto declared_vs_found = [&](long long found) {
      return "'Frames:' (line " + std::to_string(frames_line) + ") declares " + std::to_string(frames) +
             " frames but the file has " + std::to_string(found) + " frame lines";
    };
    if (cols > 0 && static_cast<unsigned long long>(frames) > lines.size() - first_frame_line) {
      // Cannot fit: say so before allocating what a corrupt count asks for.
      long long found = 0;
      for (size_t li = first_frame_line; li < lines.size(); ++li)
        found += lines[li].find_first_not_of(" \t\r\v\f") != std::string_view::npos ? 1 : 0;
      lex_.fail(lex_.last_line(), declared_vs_found(found));
    }
    bvh_.motion.resize(static_cast<Index>(frames), cols);
    // Which joint and channel each column belongs to, for messages.
    std::vector<std::pair<int, int>> owner(static_cast<size_t>(cols));
    for (size_t j = 0; j < bvh_.joints.size(); ++j)
      for (size_t k = 0; k < bvh_.joints[j].channels.size(); ++k)
        owner[static_cast<size_t>(bvh_.joints[j].first_channel) + k] = {static_cast<int>(j), static_cast<int>(k)};

    // One non-blank line per frame (a skeleton without channels has no frame lines to count).
    Index f = 0;
    for (size_t li = first_frame_line; li < lines.size(); ++li) {
      const std::string_view l = lines[li];
      const int lineno = static_cast<int>(li + 1);
      size_t p = 0;
      auto next_value = [&](std::string_view& tok) {
        while (p < l.size() && is_bvh_space(l[p])) ++p;
        if (p >= l.size()) return false;
        const size_t b = p;
        while (p < l.size() && !is_bvh_space(l[p])) ++p;
        tok = l.substr(b, p - b);
        return true;
      };
      std::string_view tok;
      {
        size_t q = 0;
        while (q < l.size() && is_bvh_space(l[q])) ++q;
        if (q == l.size()) continue;  // blank line
      }
      if (f >= static_cast<Index>(frames))
        lex_.fail(lineno, "more frame lines than the " + std::to_string(frames) + " declared by 'Frames:' (line " +
                              std::to_string(frames_line) + ")");
      Index c = 0;
      while (next_value(tok)) {
        if (c >= cols) {
          Index total = c + 1;
          while (next_value(tok)) ++total;
          lex_.fail(lineno, "frame " + std::to_string(f) + " has " + std::to_string(total) + " values, expected " +
                                std::to_string(cols) + " (one per channel)");
        }
        double v = 0;
        const NumberStatus s = parse_number(tok, v);
        if (s != NumberStatus::ok) {
          const auto [oj, ok] = owner[static_cast<size_t>(c)];
          const auto& J = bvh_.joints[static_cast<size_t>(oj)];
          const std::string where = "frame " + std::to_string(f) + ", value " + std::to_string(c) + " (" +
                                    channel_name(J.channels[static_cast<size_t>(ok)]) + " of joint '" + J.name + "')";
          if (s == NumberStatus::nonfinite) lex_.fail(lineno, "non-finite value " + quote_token(tok) + " (NaN or infinity) in " + where);
          if (s == NumberStatus::out_of_range) lex_.fail(lineno, "value " + quote_token(tok) + " out of range in " + where);
          lex_.fail(lineno, "expected a number in " + where + ", got " + quote_token(tok));
        }
        bvh_.motion(f, c) = v;
        ++c;
      }
      if (c != cols)
        lex_.fail(lineno, "frame " + std::to_string(f) + " has " + std::to_string(c) + " values, expected " +
                              std::to_string(cols) + " (one per channel)");
      ++f;
    }
    if (cols > 0 && f != static_cast<Index>(frames)) lex_.fail(lex_.last_line(), declared_vs_found(f));
  }

  BvhLexer lex_;
  Bvh bvh_;
  Index columns_ = 0;
};

// Shortest text that reads back as the same double (decimals < 0), or fixed decimals; never "-0".
inline void append_number(std::string& out, double v, int decimals) {
  char buf[64];
  const auto r = decimals < 0 ? std::to_chars(buf, buf + sizeof buf, v)
                              : std::to_chars(buf, buf + sizeof buf, v, std::chars_format::fixed, decimals);
  std::string_view s(buf, static_cast<size_t>(r.ptr - buf));
  if (!s.empty() && s[0] == '-' && s.find_first_not_of("0.", 1) == std::string_view::npos) s.remove_prefix(1);
  out.append(s);
}

}  // namespace detail

inline void Bvh::validate(const std::string& who) const {
  auto bad = [&](const std::string& what) { throw ShapeError(who + ": " + what); };
  if (joints.empty()) bad("the skeleton has no joints");
  if (!(frame_time > 0) || !std::isfinite(frame_time)) bad("frame_time must be a positive number of seconds, got " + std::to_string(frame_time));
  std::vector<char> used(static_cast<size_t>(channel_count()), 0);
  for (size_t i = 0; i < joints.size(); ++i) {
    const BvhJoint& j = joints[i];
    const std::string label = "joint " + std::to_string(i) + " '" + j.name + "'";
    if (!detail::valid_joint_name(j.name))
      bad(label + ": a name must be non-empty, without '{', '}', tabs, newlines or leading, trailing or double spaces");
    if (i == 0 && j.parent != -1) bad("joint 0 must be the root (parent -1), got parent " + std::to_string(j.parent));
    if (i > 0 && (j.parent < 0 || j.parent >= static_cast<int>(i)))
      bad(label + ": parent must be an earlier joint (one root, parents before children), got " + std::to_string(j.parent));
    for (size_t k = 0; k < i; ++k)
      if (joints[k].name == j.name) bad(label + ": duplicate joint name");
    if (!j.offset.allFinite() || (j.end_site && !j.end_site->allFinite())) bad(label + ": non-finite OFFSET");
    for (size_t a = 0; a < j.channels.size(); ++a)
      for (size_t b = a + 1; b < j.channels.size(); ++b)
        if (j.channels[a] == j.channels[b]) bad(label + ": channel " + channel_name(j.channels[a]) + " listed twice");
    for (size_t k = 0; k < j.channels.size(); ++k) {
      const Index c = j.first_channel + static_cast<Index>(k);
      if (c < 0 || c >= static_cast<Index>(used.size()) || used[static_cast<size_t>(c)])
        bad(label + ": channel columns overlap or exceed the channel count (first_channel " + std::to_string(j.first_channel) + ")");
      used[static_cast<size_t>(c)] = 1;
    }
  }
  if (motion.cols() != channel_count())
    bad("motion must be [frames, " + std::to_string(channel_count()) + "] (one column per channel), got " + shape_of(motion));
  const std::ptrdiff_t nf = fcm::detail::first_nonfinite(motion.data(), motion.size());
  if (nf >= 0)
    bad("non-finite motion value at frame " + std::to_string(nf / motion.cols()) + ", column " + std::to_string(nf % motion.cols()));
}

// Parses BVH text; `source` names it in error messages (a file name).
inline Bvh parse_bvh(std::string_view text, const std::string& source = "<string>") {
  return detail::BvhParser(text, source).parse();
}

// Reads and parses a file. IoError when it cannot be read, FormatError when it is not valid BVH.
inline Bvh read_bvh(const std::filesystem::path& path) { return parse_bvh(read_file_bytes(path), path.string()); }

// The elementary rotation about axis (0 = X, 1 = Y, 2 = Z) by `degrees`.
inline Eigen::Matrix3d axis_rotation(int axis, double degrees) {
  return detail::axis_rotation_rad(axis, degrees * detail::kDegToRad);
}

// The local transform of joint j at frame f: rotation R_j and translation t_j.
inline std::pair<Eigen::Matrix3d, Eigen::Vector3d> local_transform(const Bvh& bvh, int j, Index f,
                                                                   PositionChannels mode = PositionChannels::replace_offset) {
  const BvhJoint& joint = bvh.joints[static_cast<size_t>(j)];
  Eigen::Matrix3d r = Eigen::Matrix3d::Identity();
  Eigen::Vector3d t = joint.offset;
  for (size_t k = 0; k < joint.channels.size(); ++k) {
    const BvhChannel ch = joint.channels[k];
    const double v = bvh.motion(f, joint.first_channel + static_cast<Index>(k));
    if (is_rotation(ch))
      r = r * axis_rotation(channel_axis(ch), v);
    else if (mode == PositionChannels::replace_offset)
      t[channel_axis(ch)] = v;
    else
      t[channel_axis(ch)] += v;
  }
  return {r, t};
}

// Global positions of every joint per frame: [frames, 3 * J] (joint-major x, y, z), in BVH units; with
// opt.end_sites the End Site tips follow, one xyz triple per joint that has one, in joint order.
inline Matrix<double> forward_kinematics(const Bvh& bvh, const FkOptions& opt = {}) {
  const size_t nj = bvh.joints.size();
  if (nj == 0) throw ShapeError("forward_kinematics: the skeleton has no joints");
  if (bvh.motion.cols() != bvh.channel_count())
    throw ShapeError("forward_kinematics: motion must have " + std::to_string(bvh.channel_count()) +
                                " columns (one per channel), got " + shape_of(bvh.motion));
  Index ne = 0;
  if (opt.end_sites)
    for (const auto& j : bvh.joints) ne += j.end_site ? 1 : 0;
  Matrix<double> out(bvh.frames(), 3 * (static_cast<Index>(nj) + ne));
  std::vector<Eigen::Matrix3d> rot(nj);
  std::vector<Eigen::Vector3d> pos(nj);
  for (Index f = 0; f < bvh.frames(); ++f) {
    Index e = 0;
    for (size_t j = 0; j < nj; ++j) {
      const BvhJoint& joint = bvh.joints[j];
      auto [r, t] = local_transform(bvh, static_cast<int>(j), f, opt.position_channels);
      if (joint.parent < 0) {
        rot[j] = r;
        pos[j] = t;
      } else {
        const size_t p = static_cast<size_t>(joint.parent);
        pos[j] = pos[p] + rot[p] * t;
        rot[j] = rot[p] * r;
      }
      out.block<1, 3>(f, 3 * static_cast<Index>(j)) = pos[j].transpose();
    }
    if (opt.end_sites) {
      for (size_t j = 0; j < nj; ++j) {
        if (!bvh.joints[j].end_site) continue;
        const Eigen::Vector3d tip = pos[j] + rot[j] * *bvh.joints[j].end_site;
        out.block<1, 3>(f, 3 * (static_cast<Index>(nj) + e)) = tip.transpose();
        ++e;
      }
    }
  }
  return out;
}

struct BvhWriteOptions {
  int decimals = -1;  // -1: the shortest text that reads back as the same double; >= 0: fixed decimals
};

// BVH text: tab-indented, one statement per line (the layout line-based readers such as Blender's need),
// joints written depth-first from the root with children in index order, frame values in that order.
inline std::string format_bvh(const Bvh& bvh, const BvhWriteOptions& opt = {}) {
  bvh.validate("format_bvh");
  std::vector<std::vector<int>> kids(bvh.joints.size());
  for (size_t i = 1; i < bvh.joints.size(); ++i) kids[static_cast<size_t>(bvh.joints[i].parent)].push_back(static_cast<int>(i));
  std::string s;
  s.reserve(static_cast<size_t>(bvh.motion.size()) * 12 + bvh.joints.size() * 120 + 64);
  std::vector<int> order;  // depth-first joint order = the file's column order
  auto vec = [&](const Eigen::Vector3d& v) {
    for (int k = 0; k < 3; ++k) {
      s += ' ';
      detail::append_number(s, v[k], opt.decimals);
    }
  };
  auto emit = [&](auto& self, int j, int depth) -> void {
    const BvhJoint& joint = bvh.joints[static_cast<size_t>(j)];
    order.push_back(j);
    const std::string ind(static_cast<size_t>(depth), '\t');
    s += ind + (depth == 0 ? "ROOT " : "JOINT ") + joint.name + "\n" + ind + "{\n" + ind + "\tOFFSET";
    vec(joint.offset);
    s += "\n" + ind + "\tCHANNELS " + std::to_string(joint.channels.size());
    for (BvhChannel c : joint.channels) (s += ' ') += channel_name(c);
    s += '\n';
    for (int c : kids[static_cast<size_t>(j)]) self(self, c, depth + 1);
    if (joint.end_site) {
      s += ind + "\tEnd Site\n" + ind + "\t{\n" + ind + "\t\tOFFSET";
      vec(*joint.end_site);
      s += "\n" + ind + "\t}\n";
    }
    s += ind + "}\n";
  };
  s += "HIERARCHY\n";
  emit(emit, 0, 0);
  s += "MOTION\nFrames: " + std::to_string(bvh.frames()) + "\nFrame Time: ";
  detail::append_number(s, bvh.frame_time, -1);
  s += '\n';
  for (Index f = 0; f < bvh.frames(); ++f) {
    bool first = true;
    for (int j : order) {
      const BvhJoint& joint = bvh.joints[static_cast<size_t>(j)];
      for (size_t k = 0; k < joint.channels.size(); ++k) {
        if (!first) s += ' ';
        first = false;
        detail::append_number(s, bvh.motion(f, joint.first_channel + static_cast<Index>(k)), opt.decimals);
      }
    }
    s += '\n';
  }
  return s;
}

// Writes atomically (fcm::AtomicFile): the destination holds either its old contents or the whole file.
inline void write_bvh(const std::filesystem::path& path, const Bvh& bvh, const BvhWriteOptions& opt = {}) {
  write_file_atomically(path, format_bvh(bvh, opt));
}

}  // namespace fcm::motion
