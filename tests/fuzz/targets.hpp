// The fuzz targets: one per parser of a file a user hands us. Each takes arbitrary bytes and must either
// parse them or throw an fcm::Error (whose message names the source); any other outcome — another exception
// type, a crash, a sanitizer report, a hang, a huge allocation — is a bug. The same functions run under
// libFuzzer (tests/fuzz/libfuzzer_main.cpp, clang) and in ctest's replay of the kept corpora (replay_main.cpp).
#pragma once

#include <cstddef>
#include <cstdint>
#include <string_view>

namespace fcm_fuzz {

using Target = void (*)(std::string_view bytes);

struct NamedTarget {
  const char* name;
  Target run;
};

void bvh(std::string_view bytes);               // fcm::motion::parse_bvh, then format_bvh must parse again
void npy(std::string_view bytes);               // fcm::parse_npy as float, double and int64
void safetensors(std::string_view bytes);       // fcm::parse_safetensors, then every tensor decoded
void train_config(std::string_view bytes);      // fcm::run::parse_config_text (a training configuration)
void humanml3d_text(std::string_view bytes);    // HumanML3D texts/<id>.txt lines and split files
void vocabulary(std::string_view bytes);        // fcm::text::Vocabulary::parse, then encode and coverage
void captions_json(std::string_view bytes);     // fcm::data::parse_caption_json (the generic dataset preset)

inline constexpr NamedTarget kTargets[] = {
    {"bvh", bvh},
    {"npy", npy},
    {"safetensors", safetensors},
    {"train_config", train_config},
    {"humanml3d_text", humanml3d_text},
    {"vocabulary", vocabulary},
    {"captions_json", captions_json},
};

}  // namespace fcm_fuzz
