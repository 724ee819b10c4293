// `flowcomotion generate` and `flowcomotion check-prompts`: text to motion with a trained run directory
// (fcm/model.hpp), and the kinematic prompt checks (fcm/eval/prompts.hpp). Included by flowcomotion.cpp,
// which wires each subcommand with add_*_options + run_* and maps fcm_cli::UsageError to exit status 2.
//
//   flowcomotion generate --text "..." [--seconds S | --frames N] [--seed K] [--steps N]
//                         [--solver {euler|heun|midpoint|rk4}] [--cfg S] [--model DIR] [--batch N]
//                         [--threads N] [--features] [--quiet] --out FILE [--out FILE ...]
//   flowcomotion check-prompts [--model DIR] [--seeds N] [--solver ...] [--steps N] [--json FILE]
//
// generate: one motion (or --batch N motions with seeds K .. K+N-1, generated as one batch) of --frames N
// frames, or round(20 S) frames for --seconds S (default 120 frames, 6 s, or the model's maximum if that is
// shorter). Every --out FILE gets every sample; its extension picks the format:
//   .bvh    the SMPL-22 skeleton (fcm/motion/bvh_export.hpp), 20 fps
//   .npy    joints (T, 22, 3) float32 metres; with --features the HumanML3D features (T, 263) float32
//   .html   the self-contained viewer, captioned with the text
// With --batch N > 1, sample k goes to FILE with "_k" before the extension: out.bvh -> out_0.bvh, out_1.bvh.
// --steps (default: the run's flow.sample_steps), --solver (default: the run's flow.solver) and --cfg (the
// guidance scale, default the run's flow.cfg_scale) change the sampler, not the model. A progress bar of the
// solver steps goes to stderr when stderr is a terminal (not with --quiet); at the end the latency of each
// phase (text encoding, sampling, decoding) is printed to stderr unless --quiet.
// --model defaults to FCM_DEFAULT_MODEL_DIR (set by the build; "models/flowcomotion-small" otherwise).
//
// check-prompts: generates every case of fcm::eval::default_prompt_suite() with seeds 0 .. N-1 (default 4)
// and prints the accuracy of each attribute (turn, hand, direction); --json also writes every outcome.
//
// Errors: one line "flowcomotion: error: ..." (printed by main), exit 2 for bad usage (bad option, empty
// text, a length outside the model's range, a model directory that does not exist), 1 for bad data (a
// corrupt run directory) or I/O. Outputs: every file is first written completely under a temporary name
// next to it, and only when all are written are they renamed into place, so a failure leaves no output
// (nor temporary file) behind. Same inputs, seed and --threads: byte-identical files.
#pragma once

#include <CLI/CLI.hpp>

#include "fcm/eval/prompts.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/io/npy.hpp"
#include "fcm/model.hpp"
#include "fcm/motion/bvh_export.hpp"
#include "fcm/motion/features.hpp"
#include "fcm/motion/skeleton.hpp"
#include "fcm/viz/html_viewer.hpp"

#include <nlohmann/json.hpp>

#include <unistd.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <filesystem>
#include <iomanip>
#include <iostream>
#include <optional>
#include <set>
#include <sstream>
#include <stdexcept>
#include <string>
#include <vector>

#ifndef FCM_DEFAULT_MODEL_DIR
#define FCM_DEFAULT_MODEL_DIR "models/flowcomotion-small"
#endif

namespace fcm_cli {

namespace fs = std::filesystem;
using fcm::Index;
using fcm::Matrix;

// How the tool was called is wrong: main turns it into exit status 2.
struct UsageError : std::runtime_error {
  using std::runtime_error::runtime_error;
};

namespace gen_detail {

inline std::string lower_extension(const std::string& path) {
  std::string e = fs::path(path).extension().string();
  for (char& c : e) c = static_cast<char>(c >= 'A' && c <= 'Z' ? c - 'A' + 'a' : c);
  return e;
}

// FILE with "_k" before its extension.
inline std::string numbered(const std::string& file, Index k) {
  const fs::path p(file);
  return (p.parent_path() / (p.stem().string() + "_" + std::to_string(k) + p.extension().string())).string();
}

inline void check_output_path(const std::string& out, const std::set<std::string>& extensions, const std::string& what) {
  const std::string ext = lower_extension(out);
  if (!extensions.count(ext)) {
    std::string list;
    for (const auto& e : extensions) list += (list.empty() ? "" : ", ") + e;
    throw UsageError(out + ": " + what + " must be a " + list + " file");
  }
  const fs::path p(out);
  const fs::path dir = p.has_parent_path() ? p.parent_path() : fs::path(".");
  std::error_code ec;
  if (!fs::is_directory(dir, ec)) throw fcm::IoError(out + ": directory '" + dir.string() + "' does not exist");
  if (fs::is_directory(p, ec)) throw fcm::IoError(out + ": is a directory");
}

// Every output written in full under a temporary name next to it first; commit() renames them all. Files
// not committed (an exception on the way) are removed when the object goes away.
class StagedOutputs {
 public:
  StagedOutputs() = default;
  StagedOutputs(const StagedOutputs&) = delete;
  StagedOutputs& operator=(const StagedOutputs&) = delete;
  ~StagedOutputs() {
    for (const auto& s : staged_) {
      std::error_code ec;
      fs::remove(s.first, ec);
    }
  }

  // write(path) writes the whole file at path (atomically itself, e.g. fcm::save_npy).
  template <class Write>
  void add(const std::string& out, Write&& write) {
    fs::path tmp = out;
    tmp += ".gen-" + std::to_string(static_cast<long>(::getpid())) + "-" + std::to_string(staged_.size());
    staged_.emplace_back(tmp, out);
    try {
      write(tmp);
    } catch (const fcm::IoError& e) {
      throw fcm::IoError(out + ": cannot write: " + e.what());
    }
  }

  void commit() {
    for (auto& [tmp, out] : staged_) {
      std::error_code ec;
      fs::rename(tmp, out, ec);
      if (ec) throw fcm::IoError(out.string() + ": cannot rename the finished file into place: " + ec.message());
    }
    staged_.clear();
  }

 private:
  std::vector<std::pair<fs::path, fs::path>> staged_;
};

// A model directory that does not exist is a usage error; one that exists but is broken is bad data.
inline void check_model_dir(const std::string& dir) {
  std::error_code ec;
  if (!fs::is_directory(dir, ec))
    throw UsageError("--model " + dir + ": not a directory (a run directory written by flowcomotion train)");
}

inline fcm::AnyModel load_model(const std::string& dir, const std::string& solver) {
  check_model_dir(dir);
  try {
    return fcm::AnyModel::load(dir, solver);
  } catch (const fcm::IoError& e) {
    throw fcm::FormatError(std::string("--model: ") + e.what());  // a file of the run is missing: bad data
  }
}

// "[#######.............]  7/20 steps" redrawn in place.
class ProgressBar {
 public:
  explicit ProgressBar(bool on) : on_(on) {}
  void operator()(int done, int total) {
    if (!on_) return;
    const int width = 30, fill = total > 0 ? done * width / total : width;
    std::fprintf(stderr, "\rflowcomotion: sampling [%s%s] %d/%d steps", std::string(static_cast<size_t>(fill), '#').c_str(),
                 std::string(static_cast<size_t>(width - fill), '.').c_str(), done, total);
    if (done >= total) std::fprintf(stderr, "\n");
    std::fflush(stderr);
  }

 private:
  bool on_;
};

inline std::string fixed(double v, int digits) {
  std::ostringstream o;
  o << std::fixed << std::setprecision(digits) << v;
  return o.str();
}

}  // namespace gen_detail

// ---- generate ----------------------------------------------------------------------------------------------

struct GenerateArgs {
  std::string text;
  std::optional<double> seconds;
  std::optional<Index> frames;
  std::uint64_t seed = 0;
  int steps = 0;       // 0: the run's flow.sample_steps
  std::string solver;  // "": the run's flow.solver
  std::optional<double> cfg;
  std::string model = FCM_DEFAULT_MODEL_DIR;
  Index batch = 1;
  int threads = 1;
  bool features = false;
  bool quiet = false;
  std::vector<std::string> out;
};

inline void add_generate_options(CLI::App& app, GenerateArgs& a) {
  app.add_option("--text", a.text, "what the motion shows, e.g. \"a person walks forward, then turns left\"")->required();
  CLI::Option* sec = app.add_option_function<double>(
      "--seconds", [&a](const double& s) { a.seconds = s; }, "length in seconds (20 fps; default 6, or the model's maximum)");
  CLI::Option* fr = app.add_option_function<Index>(
      "--frames", [&a](const Index& n) { a.frames = n; }, "length in frames at 20 fps");
  sec->excludes(fr);
  app.add_option("--seed", a.seed, "noise seed; --batch N uses seeds K .. K+N-1 (default 0)");
  app.add_option("--steps", a.steps, "solver steps (default: the run's flow.sample_steps)")->check(CLI::PositiveNumber);
  app.add_option("--solver", a.solver, "ODE solver (default: the run's flow.solver)")
      ->check(CLI::IsMember({"euler", "heun", "midpoint", "rk4"}));
  app.add_option_function<double>(
         "--cfg", [&a](const double& s) { a.cfg = s; }, "classifier-free guidance scale >= 0 (default: the run's flow.cfg_scale)")
      ->check(CLI::NonNegativeNumber);
  app.add_option("--model", a.model, "run directory written by flowcomotion train (default " FCM_DEFAULT_MODEL_DIR ")");
  app.add_option("--batch", a.batch, "N samples as one batch; FILE.ext becomes FILE_0.ext .. FILE_{N-1}.ext")
      ->check(CLI::Range(Index(1), Index(4096)));
  app.add_option("--threads", a.threads, "threads per network evaluation (results depend only on this count)")
      ->check(CLI::Range(1, 256));
  app.add_flag("--features", a.features, ".npy outputs hold the (T, 263) features instead of (T, 22, 3) joints");
  app.add_flag("--quiet", a.quiet, "no progress bar and no timings on stderr");
  app.add_option("--out", a.out, "output .bvh, .npy or .html (repeat for several)")->required();
}

inline void run_generate(const GenerateArgs& a) {
  namespace gd = gen_detail;
  const std::set<std::string> kinds = {".bvh", ".npy", ".html"};
  std::vector<std::string> files;
  for (const std::string& o : a.out) {
    gd::check_output_path(o, kinds, "--out");
    for (Index k = 0; k < a.batch; ++k) files.push_back(a.batch > 1 ? gd::numbered(o, k) : o);
  }
  {
    std::set<std::string> seen;
    for (const std::string& f : files)
      if (!seen.insert(fs::weakly_canonical(f).string()).second) throw UsageError("--out " + f + " is given twice");
  }
  if (a.features && std::none_of(a.out.begin(), a.out.end(), [](const std::string& o) { return gd::lower_extension(o) == ".npy"; }))
    throw UsageError("--features applies to .npy outputs only, and no --out is a .npy file");
  if (a.text.empty() || fcm::text::tokenize_caption(a.text).empty())
    throw UsageError("--text '" + a.text + "': needs at least one word, e.g. \"a person walks forward\"");
  if (a.seconds && !(std::isfinite(*a.seconds) && *a.seconds > 0))
    throw UsageError("--seconds " + std::to_string(*a.seconds) + ": must be a finite number > 0");
  if (a.cfg && !(std::isfinite(*a.cfg) && *a.cfg >= 0))
    throw UsageError("--cfg " + std::to_string(*a.cfg) + ": must be a finite number >= 0");

  fcm::AnyModel model = gd::load_model(a.model, a.solver);
  model.set_threads(a.threads);
  const Index lo = model.min_frames(), hi = model.max_frames();
  const Index frames = a.frames ? *a.frames
                       : a.seconds ? static_cast<Index>(std::llround(*a.seconds * fcm::motion::kFps))
                                   : std::min<Index>(120, hi);
  if (frames < lo || frames > hi) {
    const std::string asked = a.seconds ? "--seconds " + gd::fixed(*a.seconds, 2) + " (" + std::to_string(frames) + " frames)"
                                        : "--frames " + std::to_string(frames);
    throw UsageError(asked + ": outside the model's range of " + std::to_string(lo) + " to " + std::to_string(hi) +
                     " frames (" + gd::fixed(lo / fcm::motion::kFps, 2) + " to " + gd::fixed(hi / fcm::motion::kFps, 2) +
                     " s at 20 fps)");
  }

  std::vector<fcm::GenerateRequest> req;
  for (Index k = 0; k < a.batch; ++k) req.push_back({a.text, frames, a.seed + static_cast<std::uint64_t>(k)});
  fcm::GenerateOptions opt;
  opt.steps = a.steps;
  opt.cfg_scale = a.cfg;
  gd::ProgressBar bar(!a.quiet && ::isatty(STDERR_FILENO));
  opt.progress = [&bar](int done, int total) { bar(done, total); };
  const std::vector<fcm::Generated> out = model.generate_batch(req, opt);

  const std::vector<int> parents(fcm::motion::kParents.begin(), fcm::motion::kParents.end());
  const std::vector<std::string> names(fcm::motion::kJointNames.begin(), fcm::motion::kJointNames.end());
  gd::StagedOutputs staged;
  for (const std::string& o : a.out) {
    const std::string ext = gd::lower_extension(o);
    for (Index k = 0; k < a.batch; ++k) {
      const fcm::Generated& g = out[static_cast<size_t>(k)];
      if (!g.joints.allFinite() || !g.features.allFinite())
        throw fcm::FormatError("the model generated non-finite values (seed " + std::to_string(g.seed) + ")");
      const std::string file = a.batch > 1 ? gd::numbered(o, k) : o;
      if (ext == ".npy") {
        const Matrix<float> m = (a.features ? g.features : g.joints).cast<float>();
        const std::vector<Index> shape = a.features ? std::vector<Index>{m.rows(), fcm::motion::kFeatureDim}
                                                    : std::vector<Index>{m.rows(), fcm::motion::kNumJoints, 3};
        staged.add(file, [&](const fs::path& p) { fcm::save_npy(p, m, shape); });
      } else if (ext == ".bvh") {
        fcm::motion::ExportOptions eo;
        eo.fps = fcm::motion::kFps;
        const std::string text = fcm::motion::format_smpl22_bvh(g.joints, eo);
        staged.add(file, [&](const fs::path& p) { fcm::write_file_atomically(p, text); });
      } else {
        fcm::viz::HtmlViewerOptions vo;
        vo.caption = g.caption;
        vo.title = "flowcomotion: " + g.caption;
        vo.fps = fcm::motion::kFps;
        const std::string html = fcm::viz::render_html_viewer(g.joints, parents, vo, names);
        staged.add(file, [&](const fs::path& p) { fcm::write_file_atomically(p, html); });
      }
    }
  }
  staged.commit();
  if (!a.quiet) {
    const fcm::GenerationTimes& t = out.front().seconds;
    std::cerr << "flowcomotion: " << a.batch << " x " << frames << " frames (" << gd::fixed(frames / fcm::motion::kFps, 2)
              << " s) with " << model.description() << "; text encoding " << gd::fixed(t.text, 3) << " s, sampling "
              << gd::fixed(t.sampling, 3) << " s, decoding " << gd::fixed(t.decoding, 3) << " s" << std::endl;
  }
}

// ---- check-prompts -----------------------------------------------------------------------------------------

struct CheckPromptsArgs {
  std::string model = FCM_DEFAULT_MODEL_DIR;
  Index seeds = 4;
  int steps = 0;
  std::string solver;
  int threads = 1;
  std::string json;
};

inline void add_check_prompts_options(CLI::App& app, CheckPromptsArgs& a) {
  app.add_option("--model", a.model, "run directory written by flowcomotion train (default " FCM_DEFAULT_MODEL_DIR ")");
  app.add_option("--seeds", a.seeds, "samples per prompt, seeds 0 .. N-1 (default 4)")->check(CLI::Range(Index(1), Index(1024)));
  app.add_option("--steps", a.steps, "solver steps (default: the run's flow.sample_steps)")->check(CLI::PositiveNumber);
  app.add_option("--solver", a.solver, "ODE solver (default: the run's flow.solver)")
      ->check(CLI::IsMember({"euler", "heun", "midpoint", "rk4"}));
  app.add_option("--threads", a.threads, "threads per network evaluation")->check(CLI::Range(1, 256));
  app.add_option("--json", a.json, "also write every outcome to this .json file");
}

inline void run_check_prompts(const CheckPromptsArgs& a) {
  namespace gd = gen_detail;
  namespace ev = fcm::eval;
  if (!a.json.empty()) gd::check_output_path(a.json, {".json"}, "--json");
  fcm::AnyModel model = gd::load_model(a.model, a.solver);
  model.set_threads(a.threads);
  ev::PromptSuite suite = ev::default_prompt_suite();
  for (ev::PromptCase& c : suite) c.frames = std::clamp(c.frames, model.min_frames(), model.max_frames());
  ev::PromptEvalOptions po;
  po.seeds = a.seeds;
  fcm::GenerateOptions go;
  go.steps = a.steps;
  const ev::PromptReport rep = ev::evaluate_prompts(model, suite, po, go);

  std::cout << "attribute   correct  accuracy\n";
  for (const auto& at : rep.attributes)
    std::cout << std::left << std::setw(11) << ev::to_string(at.attribute) << " " << std::right << std::setw(3) << at.correct
              << "/" << std::left << std::setw(4) << at.total << " " << gd::fixed(at.accuracy(), 3) << "\n";
  std::cout << std::left << std::setw(11) << "all" << " " << std::right << std::setw(3) << rep.correct() << "/" << std::left
            << std::setw(4) << rep.total() << " " << gd::fixed(rep.accuracy(), 3) << std::endl;

  if (a.json.empty()) return;
  nlohmann::json attrs = nlohmann::json::object(), cases = nlohmann::json::array();
  for (const auto& at : rep.attributes)
    attrs[ev::to_string(at.attribute)] = {{"correct", at.correct}, {"total", at.total}, {"accuracy", at.accuracy()}};
  for (const auto& o : rep.outcomes) {
    const ev::PromptCase& c = suite[o.case_index];
    cases.push_back({{"prompt", c.prompt}, {"attribute", ev::to_string(c.attribute)}, {"expected", c.expected},
                     {"frames", c.frames}, {"seed", o.seed}, {"predicted", o.predicted.label},
                     {"value", o.predicted.value}, {"correct", o.correct}});
  }
  const nlohmann::json j = {{"model", a.model}, {"description", model.description()}, {"seeds", a.seeds},
                            {"attributes", attrs}, {"accuracy", rep.accuracy()}, {"outcomes", cases}};
  try {
    fcm::write_file_atomically(a.json, j.dump(2) + "\n");
  } catch (const fcm::IoError& e) {
    throw fcm::IoError(a.json + ": cannot write: " + e.what());
  }
}

}  // namespace fcm_cli
