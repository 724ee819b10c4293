// A rig map as a JSON file, for rigs that neither a preset nor auto_rig_map (fcm/motion/retarget.hpp) reads:
//
//   {
//     "base": "auto",                       optional: "auto", "bandai", "cmu", "smpl22" or "none" (default)
//     "joints": {                           rig joint name -> SMPL joint name (fcm::motion::kJointNames),
//       "Bip01 Pelvis": "pelvis",           or null to leave a joint the base mapped unmapped
//       "Bip01 L Thigh": "left_hip",
//       "Bip01 L Clavicle": null
//     }
//   }
//
// The entries override the base; over "auto" they are also where the chains are followed from (name the
// ankles and the wrists of a rig whose names nothing recognises, and the knees, hips, elbows... are found). Every error names the file and the field: an unknown key, a joint the rig
// does not have, a value that is not an SMPL joint name; check_rig_map then checks the whole map.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/motion/bvh.hpp"
#include "fcm/motion/retarget.hpp"
#include "fcm/motion/skeleton.hpp"

#include <nlohmann/json.hpp>

#include <array>
#include <filesystem>
#include <string>
#include <string_view>
#include <vector>

namespace fcm::inline FCM_ABI::motion {

// The map `json` describes for `rig`; `file` names the JSON in messages, `rig_source` the rig.
inline RigMap rig_map_from_json(const Bvh& rig, const nlohmann::json& json, const std::string& file,
                                const std::string& rig_source = "<rig>") {
  const std::string who = "rig map '" + file + "'";
  if (!json.is_object()) throw FormatError(who + ": expected a JSON object with \"joints\" (and optionally \"base\")");
  for (const auto& [key, value] : json.items()) {
    (void)value;
    if (key != "base" && key != "joints")
      throw FormatError(who + ": unknown field \"" + key + "\" (expected \"base\" and \"joints\")");
  }
  std::string base = "none";
  if (json.contains("base")) {
    if (!json["base"].is_string()) throw FormatError(who + ": \"base\" must be a string (auto, bandai, cmu, smpl22 or none)");
    base = json["base"].get<std::string>();
  }
  if (base != "auto" && base != "bandai" && base != "cmu" && base != "smpl22" && base != "none")
    throw FormatError(who + ": \"base\": expected auto, bandai, cmu, smpl22 or none, got \"" + base + "\"");
  if (!json.contains("joints") || !json["joints"].is_object())
    throw FormatError(who + ": \"joints\" must be an object of rig joint name -> SMPL joint name");
  std::array<int, kNumJoints> given{};
  given.fill(-1);
  std::vector<int> unmapped;
  for (const auto& [name, value] : json["joints"].items()) {
    const std::string field = who + ": joints.\"" + name + "\"";
    const int t = rig.find(name);
    if (t < 0) throw FormatError(field + ": the rig '" + rig_source + "' has no joint of that name");
    if (value.is_null()) {
      unmapped.push_back(t);
      continue;
    }
    int smpl = -1;
    if (value.is_string())
      for (int j = 0; j < kNumJoints; ++j)
        if (value.get<std::string>() == kJointNames[static_cast<size_t>(j)]) smpl = j;
    if (smpl < 0) {
      std::string names;
      for (const char* n : kJointNames) names += std::string(names.empty() ? "" : ", ") + n;
      throw FormatError(field + ": expected an SMPL joint name (" + names + ") or null, got " + value.dump());
    }
    if (given[static_cast<size_t>(smpl)] >= 0)
      throw FormatError(field + ": " + kJointNames[static_cast<size_t>(smpl)] + " is already given to '" +
                        rig.joints[static_cast<size_t>(given[static_cast<size_t>(smpl)])].name + "'");
    given[static_cast<size_t>(smpl)] = t;
  }
  // The automatic map follows the chains from the given joints; a preset or none takes them as they are.
  RigMap m;
  if (base == "auto") {
    m = auto_rig_map(rig, given);
  } else {
    if (base != "none") m = rig_map_preset(rig, base, rig_source);
    for (int j = 0; j < kNumJoints; ++j)
      if (given[static_cast<size_t>(j)] >= 0) assign_rig_joint(m, j, given[static_cast<size_t>(j)]);
  }
  for (int t : unmapped)
    for (int& x : m.joint)
      if (x == t) x = -1;
  m.how = file + (base == "none" ? std::string() : " over " + m.how);
  return m;
}

inline RigMap read_rig_map(const std::filesystem::path& file, const Bvh& rig, const std::string& rig_source = "<rig>") {
  const std::string text = read_file_bytes(file);
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(text);
  } catch (const nlohmann::json::parse_error& e) {
    throw FormatError("rig map '" + file.string() + "': not valid JSON (" + e.what() + ")");
  }
  return rig_map_from_json(rig, j, file.string(), rig_source);
}

}  // namespace fcm::inline FCM_ABI::motion
