#include "targets.hpp"

#include "fcm/core/error.hpp"
#include "fcm/data/humanml3d.hpp"
#include "fcm/data/prepare.hpp"
#include "fcm/io/npy.hpp"
#include "fcm/io/safetensors.hpp"
#include "fcm/motion/bvh.hpp"
#include "fcm/run/config.hpp"
#include "fcm/text/vocabulary.hpp"

#include <cstdio>
#include <cstdlib>
#include <string>

namespace fcm_fuzz {
namespace {

// A property every accepted input must have failed: report and abort, so libFuzzer keeps the input.
[[noreturn]] void violated(const char* target, const std::string& what) {
  std::fprintf(stderr, "fuzz target %s: %s\n", target, what.c_str());
  std::abort();
}

template <class F>
void expect_fcm_error_or_success(F&& f) {
  try {
    f();
  } catch (const fcm::Error&) {
    // the documented outcome for bad input
  }
}

}  // namespace

void bvh(std::string_view bytes) {
  fcm::motion::Bvh parsed;
  try {
    parsed = fcm::motion::parse_bvh(bytes, "fuzz.bvh");
  } catch (const fcm::Error&) {
    return;
  }
  // What we accept we must be able to write, and what we write we must read back with the same shape.
  std::string written;
  try {
    written = fcm::motion::format_bvh(parsed);
  } catch (const fcm::Error& e) {
    violated("bvh", std::string("format_bvh refused a parsed file: ") + e.what());
  }
  try {
    const fcm::motion::Bvh again = fcm::motion::parse_bvh(written, "fuzz-rewritten.bvh");
    if (again.joints.size() != parsed.joints.size() || again.motion.rows() != parsed.motion.rows() ||
        again.motion.cols() != parsed.motion.cols())
      violated("bvh", "the rewritten file has another shape");
  } catch (const fcm::Error& e) {
    violated("bvh", std::string("parse_bvh refused what format_bvh wrote: ") + e.what());
  }
}

void npy(std::string_view bytes) {
  expect_fcm_error_or_success([&] { (void)fcm::parse_npy<float>(bytes, "fuzz.npy"); });
  expect_fcm_error_or_success([&] { (void)fcm::parse_npy<double>(bytes, "fuzz.npy"); });
  expect_fcm_error_or_success([&] { (void)fcm::parse_npy<std::int64_t>(bytes, "fuzz.npy"); });
}

void safetensors(std::string_view bytes) {
  expect_fcm_error_or_success([&] {
    const fcm::SafetensorsFile f = fcm::parse_safetensors(bytes, "fuzz.safetensors");
    for (const auto& [name, t] : f.tensors) {
      (void)t.values<float>();
      (void)t.matrix<double>();
    }
  });
}

void train_config(std::string_view bytes) {
  expect_fcm_error_or_success([&] { (void)fcm::run::parse_config_text(std::string(bytes), "fuzz.json"); });
}

void humanml3d_text(std::string_view bytes) {
  expect_fcm_error_or_success([&] { (void)fcm::data::parse_caption_text(bytes, "fuzz.txt"); });
  expect_fcm_error_or_success([&] { (void)fcm::data::parse_split_text(bytes, "fuzz-split.txt"); });
}

void vocabulary(std::string_view bytes) {
  expect_fcm_error_or_success([&] {
    const fcm::text::Vocabulary v = fcm::text::Vocabulary::parse(bytes, "fuzz.json");
    (void)v.encode("a person walks forward and waves");
    (void)v.coverage("a person walks forward and waves");
  });
}

void captions_json(std::string_view bytes) {
  expect_fcm_error_or_success([&] { (void)fcm::data::parse_caption_json(bytes, "captions file 'fuzz.json'"); });
}

}  // namespace fcm_fuzz
