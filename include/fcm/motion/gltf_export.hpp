// An animated skeleton (any Bvh: our SMPL-22 export, a retargeted rig, an imported clip) as glTF 2.0, the
// format game engines, three.js, Blender and the web viewers read: a .gltf (JSON with the binary buffer
// inlined as a base64 data URI, one file) or a .glb (the binary container).
//
// What the file holds:
//   * one node per joint, named as the joint, in the joint hierarchy; each node's rest transform is the
//     first frame's local transform, so a viewer that does not play animations still shows the first pose;
//   * a skin over those nodes, bound in that first pose (inverse bind matrices = inverses of the joints'
//     world transforms at frame 0);
//   * a visible mesh skinned to it: one four-sided double pyramid per bone (from a joint to each child and
//     to its End Site), rigidly weighted to the joint it leaves, flat-shaded, one grey material;
//   * one animation: a rotation sampler per joint and a translation sampler per joint whose translation moves
//     (the root; every joint of a file with position channels that vary), LINEAR, at the motion's frame rate.
//     Consecutive quaternions are kept in one hemisphere (q and -q are the same rotation, but LINEAR
//     interpolation between them would spin the joint the long way round).
// Units and axes: glTF is metres, +Y up, +Z the asset's front, +X its left, which are our axes; a rig in
// other units or axes gives GltfOptions::unit (metres per BVH unit) and axes (BVH -> glTF), applied at the
// root (its translation and rotation), so local rotations below it are the file's own.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/motion/bvh.hpp"

#include <Eigen/Core>
#include <Eigen/Geometry>
#include <nlohmann/json.hpp>

#include <algorithm>
#include <array>
#include <cctype>
#include <cmath>
#include <cstdint>
#include <filesystem>
#include <limits>
#include <string>
#include <string_view>
#include <vector>

namespace fcm::inline FCM_ABI::motion {

struct GltfOptions {
  double unit = 1.0;                                   // metres per BVH unit (0.01 for centimetres)
  Eigen::Matrix3d axes = Eigen::Matrix3d::Identity();  // BVH axes -> glTF's (Y up, +Z front, +X left)
  double bone_width = 0.12;                            // a bone pyramid's half width, per unit of its length
  double max_bone_width = 0.03;                        // ... at most (metres)
  std::string name = "flowcomotion";                   // scene, skin and animation name
};

namespace gltf_detail {

// Little-endian binary buffer with 4-byte aligned views.
struct Buffer {
  std::string bytes;
  nlohmann::json views = nlohmann::json::array();
  nlohmann::json accessors = nlohmann::json::array();

  int add_view(const void* data, size_t n, int target) {
    while (bytes.size() % 4) bytes.push_back('\0');
    nlohmann::json v = {{"buffer", 0}, {"byteOffset", bytes.size()}, {"byteLength", n}};
    if (target) v["target"] = target;
    bytes.append(static_cast<const char*>(data), n);
    views.push_back(v);
    return static_cast<int>(views.size()) - 1;
  }
  // A float accessor of `count` elements of `comps` components; min/max when asked (the float values' own).
  int add_floats(const std::vector<float>& v, int comps, const char* type, int target, bool bounds) {
    const int view = add_view(v.data(), v.size() * sizeof(float), target);
    nlohmann::json a = {{"bufferView", view}, {"componentType", 5126}, {"count", v.size() / static_cast<size_t>(comps)}, {"type", type}};
    if (bounds) {
      std::vector<float> lo(static_cast<size_t>(comps), std::numeric_limits<float>::infinity()),
          hi(static_cast<size_t>(comps), -std::numeric_limits<float>::infinity());
      for (size_t i = 0; i < v.size(); ++i) {
        const size_t c = i % static_cast<size_t>(comps);
        lo[c] = std::min(lo[c], v[i]);
        hi[c] = std::max(hi[c], v[i]);
      }
      a["min"] = lo;
      a["max"] = hi;
    }
    accessors.push_back(a);
    return static_cast<int>(accessors.size()) - 1;
  }
  int add_u16(const std::vector<std::uint16_t>& v, const char* type, int comps, int target) {
    const int view = add_view(v.data(), v.size() * sizeof(std::uint16_t), target);
    accessors.push_back({{"bufferView", view}, {"componentType", 5123}, {"count", v.size() / static_cast<size_t>(comps)}, {"type", type}});
    return static_cast<int>(accessors.size()) - 1;
  }
};

inline std::string base64(std::string_view in) {
  static constexpr char k[] = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
  std::string out;
  out.reserve((in.size() + 2) / 3 * 4);
  size_t i = 0;
  for (; i + 2 < in.size(); i += 3) {
    const unsigned v = (static_cast<unsigned char>(in[i]) << 16) | (static_cast<unsigned char>(in[i + 1]) << 8) | static_cast<unsigned char>(in[i + 2]);
    for (int s : {18, 12, 6, 0}) out += k[(v >> s) & 63];
  }
  if (i < in.size()) {
    unsigned v = static_cast<unsigned char>(in[i]) << 16;
    if (i + 1 < in.size()) v |= static_cast<unsigned char>(in[i + 1]) << 8;
    out += k[(v >> 18) & 63];
    out += k[(v >> 12) & 63];
    out += i + 1 < in.size() ? k[(v >> 6) & 63] : '=';
    out += '=';
  }
  return out;
}

// JSON text; joint names that are not valid UTF-8 (BVH files from older tools are often Latin-1) get U+FFFD
// instead of stopping the export (glTF requires UTF-8).
inline std::string json_text(const nlohmann::json& j) { return j.dump(-1, ' ', false, nlohmann::json::error_handler_t::replace); }

struct Document {
  nlohmann::json json;
  std::string bin;
};

inline Document build(const Bvh& bvh, const GltfOptions& opt) {
  const std::string who = "glTF export";
  bvh.validate(who);
  if (bvh.frames() < 1) throw ShapeError(who + ": the motion has no frames");
  if (!(opt.unit > 0) || !std::isfinite(opt.unit)) throw ConfigError(who + ": GltfOptions::unit must be positive metres per unit");
  if (!opt.axes.allFinite() || !(opt.axes * opt.axes.transpose()).isIdentity(1e-9) || opt.axes.determinant() < 0)
    throw ConfigError(who + ": GltfOptions::axes must be a rotation matrix");
  if (bvh.joints.size() > 65535) throw ShapeError(who + ": more than 65535 joints");
  const size_t nj = bvh.joints.size();
  const Index nf = bvh.frames();
  const double fps = 1.0 / bvh.frame_time;

  // Local transforms per frame (metres, glTF axes at the root).
  std::vector<std::vector<Eigen::Quaterniond>> rot(nj, std::vector<Eigen::Quaterniond>(static_cast<size_t>(nf)));
  std::vector<std::vector<Eigen::Vector3d>> tr(nj, std::vector<Eigen::Vector3d>(static_cast<size_t>(nf)));
  for (Index f = 0; f < nf; ++f)
    for (size_t j = 0; j < nj; ++j) {
      auto [r, t] = local_transform(bvh, static_cast<int>(j), f);
      if (bvh.joints[j].parent < 0) {
        r = opt.axes * r;
        t = opt.axes * t;
      }
      Eigen::Quaterniond q(r);
      q.normalize();
      if (f > 0 && q.coeffs().dot(rot[j][static_cast<size_t>(f - 1)].coeffs()) < 0) q.coeffs() *= -1;
      rot[j][static_cast<size_t>(f)] = q;
      tr[j][static_cast<size_t>(f)] = opt.unit * t;
    }
  // World transforms at frame 0: the bind pose.
  std::vector<Eigen::Matrix4d> world(nj);
  for (size_t j = 0; j < nj; ++j) {
    Eigen::Matrix4d m = Eigen::Matrix4d::Identity();
    m.block<3, 3>(0, 0) = rot[j][0].toRotationMatrix();
    m.block<3, 1>(0, 3) = tr[j][0];
    const int p = bvh.joints[j].parent;
    world[j] = p < 0 ? m : Eigen::Matrix4d(world[static_cast<size_t>(p)] * m);
  }

  Buffer buf;
  nlohmann::json nodes = nlohmann::json::array();
  for (size_t j = 0; j < nj; ++j) {
    const Eigen::Quaterniond& q = rot[j][0];
    nlohmann::json n = {{"name", bvh.joints[j].name},
                        {"translation", {tr[j][0].x(), tr[j][0].y(), tr[j][0].z()}},
                        {"rotation", {q.x(), q.y(), q.z(), q.w()}}};
    nlohmann::json kids = nlohmann::json::array();
    for (int c : bvh.children(static_cast<int>(j))) kids.push_back(c);
    if (!kids.empty()) n["children"] = kids;
    nodes.push_back(n);
  }

  // Bone geometry in the bind pose, each pyramid weighted to the joint it leaves.
  std::vector<float> pos, nrm, wts;
  std::vector<std::uint16_t> jnt;
  auto bone = [&](size_t j, const Eigen::Vector3d& a, const Eigen::Vector3d& b) {
    const Eigen::Vector3d d = b - a;
    const double len = d.norm();
    if (len < 1e-6) return;
    const Eigen::Vector3d axis = d / len;
    Eigen::Vector3d side = axis.unitOrthogonal();
    const Eigen::Vector3d other = axis.cross(side);
    const double w = std::min(opt.bone_width * len, opt.max_bone_width);
    const Eigen::Vector3d mid = a + 0.2 * d;
    const std::array<Eigen::Vector3d, 4> ring = {mid + w * side, mid + w * other, mid - w * side, mid - w * other};
    auto tri = [&](const Eigen::Vector3d& p0, const Eigen::Vector3d& p1, const Eigen::Vector3d& p2) {
      const Eigen::Vector3d n = (p1 - p0).cross(p2 - p0).normalized();
      for (const Eigen::Vector3d* p : {&p0, &p1, &p2}) {
        for (int k = 0; k < 3; ++k) {
          pos.push_back(static_cast<float>((*p)[k]));
          nrm.push_back(static_cast<float>(n[k]));
        }
        jnt.insert(jnt.end(), {static_cast<std::uint16_t>(j), 0, 0, 0});
        wts.insert(wts.end(), {1.0f, 0.0f, 0.0f, 0.0f});
      }
    };
    for (size_t k = 0; k < 4; ++k) {
      const Eigen::Vector3d& r0 = ring[k];
      const Eigen::Vector3d& r1 = ring[(k + 1) % 4];
      tri(a, r1, r0);  // outward: the ring runs counter-clockwise seen from the head
      tri(b, r0, r1);
    }
  };
  for (size_t j = 0; j < nj; ++j) {
    const Eigen::Vector3d a = world[j].block<3, 1>(0, 3);
    for (int c : bvh.children(static_cast<int>(j))) bone(j, a, world[static_cast<size_t>(c)].block<3, 1>(0, 3));
    if (bvh.joints[j].end_site) {
      const Eigen::Vector3d tip = a + world[j].block<3, 3>(0, 0) * (opt.unit * *bvh.joints[j].end_site);
      bone(j, a, tip);
    }
  }
  if (pos.empty()) throw ShapeError(who + ": the skeleton has no bone of non-zero length to draw");
  const int a_pos = buf.add_floats(pos, 3, "VEC3", 34962, true);
  const int a_nrm = buf.add_floats(nrm, 3, "VEC3", 34962, false);
  const int a_jnt = buf.add_u16(jnt, "VEC4", 4, 34962);
  const int a_wts = buf.add_floats(wts, 4, "VEC4", 34962, false);
  std::vector<float> ibm;
  for (size_t j = 0; j < nj; ++j) {
    Eigen::Matrix4d inv = world[j].inverse();
    inv.row(3) << 0, 0, 0, 1;
    for (int c = 0; c < 4; ++c)
      for (int r = 0; r < 4; ++r) ibm.push_back(static_cast<float>(inv(r, c)));  // column-major
  }
  const int a_ibm = buf.add_floats(ibm, 16, "MAT4", 0, false);

  std::vector<float> times(static_cast<size_t>(nf));
  for (Index f = 0; f < nf; ++f) times[static_cast<size_t>(f)] = static_cast<float>(static_cast<double>(f) / fps);
  const int a_time = buf.add_floats(times, 1, "SCALAR", 0, true);
  nlohmann::json samplers = nlohmann::json::array(), channels = nlohmann::json::array();
  for (size_t j = 0; j < nj; ++j) {
    std::vector<float> q;
    for (const auto& x : rot[j])
      for (double c : {x.x(), x.y(), x.z(), x.w()}) q.push_back(static_cast<float>(c));
    samplers.push_back({{"input", a_time}, {"output", buf.add_floats(q, 4, "VEC4", 0, false)}, {"interpolation", "LINEAR"}});
    channels.push_back({{"sampler", samplers.size() - 1}, {"target", {{"node", j}, {"path", "rotation"}}}});
    bool moves = false;
    for (const auto& t : tr[j]) moves = moves || (t - tr[j][0]).norm() > 0;
    if (!moves && bvh.joints[j].parent >= 0) continue;
    std::vector<float> t3;
    for (const auto& t : tr[j])
      for (int k = 0; k < 3; ++k) t3.push_back(static_cast<float>(t[k]));
    samplers.push_back({{"input", a_time}, {"output", buf.add_floats(t3, 3, "VEC3", 0, false)}, {"interpolation", "LINEAR"}});
    channels.push_back({{"sampler", samplers.size() - 1}, {"target", {{"node", j}, {"path", "translation"}}}});
  }

  const size_t mesh_node = nj;
  nlohmann::json joints = nlohmann::json::array();
  for (size_t j = 0; j < nj; ++j) joints.push_back(j);
  nodes.push_back({{"name", opt.name + " bones"}, {"mesh", 0}, {"skin", 0}});
  Document doc;
  doc.json = {
      {"asset", {{"version", "2.0"}, {"generator", "fcm (FlowCoMotion in C++) motion/gltf_export.hpp"}}},
      {"scene", 0},
      {"scenes", {{{"name", opt.name}, {"nodes", {0, mesh_node}}}}},
      {"nodes", nodes},
      {"skins", {{{"name", opt.name}, {"joints", joints}, {"skeleton", 0}, {"inverseBindMatrices", a_ibm}}}},
      {"meshes",
       {{{"name", opt.name + " bones"},
         {"primitives",
          {{{"attributes", {{"POSITION", a_pos}, {"NORMAL", a_nrm}, {"JOINTS_0", a_jnt}, {"WEIGHTS_0", a_wts}}},
            {"material", 0},
            {"mode", 4}}}}}}},
      {"materials",
       {{{"name", "bone"}, {"pbrMetallicRoughness", {{"baseColorFactor", {0.72, 0.74, 0.78, 1.0}}, {"metallicFactor", 0.0}, {"roughnessFactor", 0.6}}}}}},
      {"animations", {{{"name", opt.name}, {"samplers", samplers}, {"channels", channels}}}},
      {"accessors", buf.accessors},
      {"bufferViews", buf.views},
  };
  while (buf.bytes.size() % 4) buf.bytes.push_back('\0');
  doc.bin = std::move(buf.bytes);
  return doc;
}

}  // namespace gltf_detail

// .gltf text: the JSON with the buffer inlined as a data URI.
inline std::string format_gltf(const Bvh& bvh, const GltfOptions& opt = {}) {
  gltf_detail::Document d = gltf_detail::build(bvh, opt);
  d.json["buffers"] = {{{"byteLength", d.bin.size()}, {"uri", "data:application/octet-stream;base64," + gltf_detail::base64(d.bin)}}};
  return gltf_detail::json_text(d.json) + "\n";
}

// .glb bytes: the binary container (JSON chunk, BIN chunk).
inline std::string format_glb(const Bvh& bvh, const GltfOptions& opt = {}) {
  gltf_detail::Document d = gltf_detail::build(bvh, opt);
  d.json["buffers"] = {{{"byteLength", d.bin.size()}}};
  std::string json = gltf_detail::json_text(d.json);
  while (json.size() % 4) json.push_back(' ');
  auto u32 = [](std::string& s, std::uint32_t v) {
    for (int k = 0; k < 4; ++k) s.push_back(static_cast<char>((v >> (8 * k)) & 0xff));
  };
  std::string out;
  u32(out, 0x46546C67u);  // "glTF"
  u32(out, 2);
  u32(out, static_cast<std::uint32_t>(12 + 8 + json.size() + 8 + d.bin.size()));
  u32(out, static_cast<std::uint32_t>(json.size()));
  u32(out, 0x4E4F534Au);  // "JSON"
  out += json;
  u32(out, static_cast<std::uint32_t>(d.bin.size()));
  u32(out, 0x004E4942u);  // "BIN"
  out += d.bin;
  return out;
}

// Writes .gltf or .glb (by the extension, case-insensitively) atomically; ConfigError for another extension.
inline void write_gltf(const std::filesystem::path& path, const Bvh& bvh, const GltfOptions& opt = {}) {
  std::string ext = path.extension().string();
  for (char& c : ext) c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
  if (ext != ".gltf" && ext != ".glb")
    throw ConfigError("write_gltf: '" + path.string() + "': expected a .gltf or .glb file name");
  write_file_atomically(path, ext == ".glb" ? format_glb(bvh, opt) : format_gltf(bvh, opt));
}

}  // namespace fcm::inline FCM_ABI::motion
