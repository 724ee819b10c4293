// flowcomotion generate {--text "..." | --segment "..." S ...} [--seconds S | --frames N] [--seed K] [--steps N]
//                       [--solver {euler|heun|midpoint|rk4}] [--cfg S] [--model DIR] [--batch N]
//                       [--threads N] [--precision {fp32|bf16}] [--features] [--quiet] --out FILE [--out FILE ...]
//
// Text to motion with a trained run directory (fcm/model.hpp): one motion (or --batch N motions with seeds
// K .. K+N-1, generated as one batch) of --frames N frames, or round(20 S) frames for --seconds S (default 120
// frames, 6 s, or the model's maximum if that is shorter). Every --out FILE gets every sample; its extension
// picks the format:
//   .bvh    the SMPL-22 skeleton (fcm/motion/bvh_export.hpp), 20 fps
//   .npy    joints (T, 22, 3) float32 metres; with --features the HumanML3D features (T, 263) float32
//   .html   the self-contained viewer, captioned with the text
//   .gltf / .glb   glTF 2.0 (fcm/motion/gltf_export.hpp): the skeleton, a skin with bone geometry, the animation
// --target RIG.bvh [--map FILE | --preset NAME] [--units U] [--up y|z] puts the motion on that rig
// (fcm/motion/retarget.hpp, docs/retarget.md): .bvh, .gltf, .glb and .html outputs are the rig animated at its
// own rate; .npy outputs stay SMPL-22 joints (or features).
// With --batch N > 1, sample k goes to FILE with "_k" before the extension: out.bvh -> out_0.bvh, out_1.bvh.
// --steps (default: the run's flow.sample_steps), --solver (default: the run's flow.solver) and --cfg (the
// guidance scale, default the run's flow.cfg_scale) change the sampler, not the model. A progress bar of the
// solver steps goes to stderr when stderr is a terminal (not with --quiet); at the end the latency of each
// phase (text encoding, sampling, decoding) is printed to stderr unless --quiet.
// --precision bf16 runs the flow head's weight products in bfloat16 (fcm::Model::set_precision); the matrix
// kernel (AVX-512, AVX2 or Eigen's, chosen from the CPU and the FCM_ISA environment variable) is named in the
// timing line.
// --prefix FILE [--skeleton S] [--blend N] continues the motion in FILE (fcm::Model::continue_motion,
// docs/control.md): each output holds FILE's frames unchanged, then --seconds / --frames new ones (default 3 s).
// --keyframe FILE[#FRAME]@SECONDS (repeated) makes a motion of --seconds that passes through the keyframes
// (fcm::Model::inbetween): FILE's motion (or only its frame FRAME) at SECONDS, its frames unchanged.
// --edit FILE [--edit-joints SET] [--edit-range A:B] regenerates the joints of SET (default upper) over
// seconds [A, B] of FILE's motion to follow --text (fcm::Model::edit); the rest of FILE is kept bit for bit.
// --segment TEXT SECONDS (repeated, instead of --text) makes one long motion of those parts in order, each
// continuing the last (fcm::Model::generate_sequence); its length has no limit.
// --model defaults to FCM_DEFAULT_MODEL_DIR (set by the build; "models/flowcomotion-small" otherwise).
//
// Errors: exit 2 for bad usage (bad option, empty text, a length outside the model's range, a model directory
// that does not exist), 1 for bad data (a corrupt run directory) or I/O. Outputs: every file is first written
// completely under a temporary name next to it, and only when all are written are they renamed into place,
// so a failure leaves no output (nor temporary file) behind. Same inputs, seed and --threads: byte-identical
// files.
#include "common.hpp"
#include "rig.hpp"

#include "fcm/io/atomic_file.hpp"
#include "fcm/model.hpp"
#include "fcm/motion/skeleton.hpp"
#include "fcm/text/vocabulary.hpp"

#include <unistd.h>

#include <algorithm>
#include <charconv>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <iostream>
#include <utility>

namespace fcm_cli {

namespace {

// FILE with "_k" before its extension.
std::string numbered(const std::string& file, Index k) {
  const fs::path p(file);
  return (p.parent_path() / (p.stem().string() + "_" + std::to_string(k) + p.extension().string())).string();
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
    writing(out, [&] { write(tmp); });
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
  std::string precision = "fp32";
  bool features = false;
  bool quiet = false;
  bool raw_feet = false;
  double smooth = 0;  // --smooth SIGMA: the clean-up's optional smoothing (frames)
  std::vector<std::string> out;
  // --segment TEXT SECONDS ...: one long motion. The seconds are read here, not by CLI11 (its pair-of-number
  // conversion trips GCC 12's -Wmaybe-uninitialized), so that a bad number names its segment.
  std::vector<std::pair<std::string, std::string>> segments;
  std::optional<std::string> prefix;    // --prefix FILE: continue this motion (docs/control.md)
  std::optional<std::string> skeleton;  // of a .bvh prefix or keyframe
  std::vector<std::string> keyframes;   // --keyframe FILE[#FRAME]@SECONDS
  std::optional<std::string> edit;      // --edit FILE: regenerate part of this motion
  std::string edit_joints = "upper";
  std::optional<std::string> edit_range;  // A:B seconds
  Index blend = 8;
  RigArgs rig;  // --target RIG.bvh and its map
};

// The SECONDS of --segment number i + 1, as a number.
// --keyframe FILE[#FRAME]@SECONDS -> the motion (all of FILE, or its frame FRAME) at frame round(SECONDS * 20).
struct KeyframeArg {
  std::string file;
  std::optional<Index> frame;
  double seconds = 0;
};
KeyframeArg parse_keyframe(const std::string& arg) {
  const auto bad = [&](const std::string& why) {
    return UsageError("--keyframe " + arg + ": " + why + " (expected FILE@SECONDS or FILE#FRAME@SECONDS, e.g. "
                      "--keyframe pose.bvh@2.5 or --keyframe walk.bvh#40@2.5)");
  };
  const size_t at = arg.rfind('@');
  if (at == std::string::npos || at == 0) throw bad("no @SECONDS");
  KeyframeArg k;
  const std::string when = arg.substr(at + 1);
  const auto [end, ec] = std::from_chars(when.data(), when.data() + when.size(), k.seconds);
  if (when.empty() || ec != std::errc() || end != when.data() + when.size() || !std::isfinite(k.seconds))
    throw bad("'" + when + "' is not a number of seconds");
  if (k.seconds < 0) throw bad("the time must be >= 0");
  k.file = arg.substr(0, at);
  const size_t hash = k.file.rfind('#');
  if (hash != std::string::npos) {
    const std::string n = k.file.substr(hash + 1);
    Index f = 0;
    const auto [e2, ec2] = std::from_chars(n.data(), n.data() + n.size(), f);
    if (n.empty() || ec2 != std::errc() || e2 != n.data() + n.size() || f < 0) throw bad("'#" + n + "' is not a frame number");
    k.frame = f;
    k.file = k.file.substr(0, hash);
  }
  if (k.file.empty()) throw bad("no file");
  return k;
}

double segment_seconds(size_t i, const std::pair<std::string, std::string>& segment) {
  const std::string& v = segment.second;
  double secs = 0;
  const auto [end, ec] = std::from_chars(v.data(), v.data() + v.size(), secs);
  if (ec != std::errc() || end != v.data() + v.size())
    throw UsageError("--segment " + std::to_string(i + 1) + " '" + segment.first + "' " + v +
                     ": the seconds must be a number, e.g. --segment \"a person walks forward\" 4");
  return secs;
}

void run_generate(const GenerateArgs& a) {
  {
    // Distinct --out files have distinct numbered names (FILE_k.ext), so only the given names need checking;
    // nothing here grows with --batch before the model has said the batch fits (Model::generation_bytes).
    std::set<std::string> seen;
    for (const std::string& o : a.out) {
      check_output(o, {".bvh", ".npy", ".html", ".gltf", ".glb"}, "--out must be a .bvh, .html, .npy, .gltf or .glb file");
      if (!seen.insert(fs::weakly_canonical(o).string()).second) throw UsageError("--out " + o + " is given twice");
    }
  }
  if (a.features && std::none_of(a.out.begin(), a.out.end(), [](const std::string& o) { return lower_extension(o) == ".npy"; }))
    throw UsageError("--features applies to .npy outputs only, and no --out is a .npy file");
  if (a.prefix && a.features)
    throw UsageError("--features does not apply with --prefix: the output is joints joined onto the prefix's "
                     "(write .npy joints, .bvh or .html)");
  if (a.raw_feet && a.smooth > 0) throw UsageError("--smooth is part of the foot clean-up, which --raw-feet turns off");
  if (a.skeleton && !a.prefix && a.keyframes.empty() && !a.edit)
    throw UsageError("--skeleton applies to a .bvh --prefix, --keyframe or --edit only");
  if (!a.edit && (a.edit_range || a.edit_joints != "upper"))
    throw UsageError("--edit-joints and --edit-range apply with --edit FILE only");
  if (a.edit) {
    if (a.prefix || !a.keyframes.empty() || !a.segments.empty())
      throw UsageError("--edit cannot be combined with --prefix, --keyframe or --segment");
    if (a.seconds || a.frames) throw UsageError("--seconds / --frames do not apply with --edit (the motion keeps its length)");
    if (a.features)
      throw UsageError("--features does not apply with --edit: the output is the edited joints (write .npy joints, .bvh or .html)");
  }
  if (!a.keyframes.empty()) {
    if (a.prefix) throw UsageError("--keyframe and --prefix cannot be combined yet (give the prefix as a keyframe at 0)");
    if (!a.segments.empty()) throw UsageError("--keyframe and --segment cannot be combined yet");
    if (a.features)
      throw UsageError("--features does not apply with --keyframe: the output is joints placed onto the keyframes "
                       "(write .npy joints, .bvh or .html)");
  }
  if (!a.segments.empty()) {
    if (!a.text.empty())
      throw UsageError("--text and --segment exclude each other (--segment TEXT SECONDS gives each part's text)");
    if (a.seconds || a.frames)
      throw UsageError("--seconds / --frames do not apply with --segment (each segment has its seconds)");
    if (a.prefix) throw UsageError("--prefix and --segment cannot be combined yet");
    for (size_t i = 0; i < a.segments.size(); ++i) {
      const std::string& text = a.segments[i].first;
      const double secs = segment_seconds(i, a.segments[i]);
      if (text.empty() || fcm::text::tokenize_caption(text).empty())
        throw UsageError("--segment " + std::to_string(i + 1) + " '" + text + "': needs at least one word");
      if (!(std::isfinite(secs) && secs * fcm::motion::kFps >= 1))
        throw UsageError("--segment " + std::to_string(i + 1) + " '" + text + "' " + fixed(secs, 2) +
                         ": the seconds must be finite and at least one frame (0.05)");
    }
  } else if (a.text.empty() || fcm::text::tokenize_caption(a.text).empty()) {
    throw UsageError("--text '" + a.text + "': needs at least one word, e.g. \"a person walks forward\" (or give "
                     "--segment TEXT SECONDS)");
  }
  if (a.seconds && !(std::isfinite(*a.seconds) && *a.seconds > 0))
    throw UsageError("--seconds " + std::to_string(*a.seconds) + ": must be a finite number > 0");
  if (a.cfg && !(std::isfinite(*a.cfg) && *a.cfg >= 0))
    throw UsageError("--cfg " + std::to_string(*a.cfg) + ": must be a finite number >= 0");

  // The rig first: a bad --target or map is reported before the model loads.
  const bool on_rig = a.rig.target || a.rig.map || a.rig.preset || a.rig.units || a.rig.up != "y" || a.rig.keep_channel_orders;
  std::optional<Rig> rig;
  if (on_rig) {
    rig = load_rig(a.rig);
    if (std::none_of(a.out.begin(), a.out.end(), [](const std::string& o) { return lower_extension(o) != ".npy"; }))
      throw UsageError("--target puts the motion on the rig in .bvh, .gltf, .glb and .html outputs, and no --out is one");
  }

  fcm::AnyModel model = load_model(a.model, a.solver);
  model.set_threads(a.threads);
  set_precision(model, a.precision);
  // With --prefix, the length is that of the new part, which leaves room in the model's window for the prefix.
  const Index lo = a.prefix ? 1 : model.min_frames();
  const Index hi = a.prefix ? model.max_frames() - fcm::kMinPrefixFrames : model.max_frames();
  const Index frames = a.frames ? *a.frames
                       : a.seconds ? static_cast<Index>(std::llround(*a.seconds * fcm::motion::kFps))
                                   : std::min<Index>(a.prefix ? 60 : 120, hi);
  if (frames < lo || frames > hi) {
    const std::string asked = a.seconds ? "--seconds " + fixed(*a.seconds, 2) + " (" + std::to_string(frames) + " frames)"
                                        : "--frames " + std::to_string(frames);
    throw UsageError(asked + ": outside the model's range of " + std::to_string(lo) + " to " + std::to_string(hi) +
                     " frames (" + fixed(lo / fcm::motion::kFps, 2) + " to " + fixed(hi / fcm::motion::kFps, 2) +
                     " s at 20 fps" + (a.prefix ? std::string(", new frames after --prefix") : std::string()) + ")");
  }
  // --edit: the motion, the joints and the frames to regenerate.
  Matrix<double> edited;
  fcm::motion::JointMask edit_mask{};
  Index edit_first = 0, edit_last = 0;
  if (a.edit) {
    try {
      edit_mask = fcm::motion::parse_joint_set(a.edit_joints);
    } catch (const fcm::ConfigError& e) {
      throw UsageError(std::string("--edit-joints: ") + e.what());
    }
    edited = to_joints(read_motion(*a.edit, a.skeleton, std::nullopt));
    edit_last = edited.rows() - 1;
    if (a.edit_range) {
      const std::string& r = *a.edit_range;
      const size_t colon = r.find(':');
      double from = 0, to = 0;
      const auto number = [](const std::string& v, double& x) {
        const auto [end, ec] = std::from_chars(v.data(), v.data() + v.size(), x);
        return !v.empty() && ec == std::errc() && end == v.data() + v.size() && std::isfinite(x);
      };
      if (colon == std::string::npos || !number(r.substr(0, colon), from) || !number(r.substr(colon + 1), to) || from < 0 || to <= from)
        throw UsageError("--edit-range " + r + ": expected START:END in seconds with 0 <= START < END, e.g. --edit-range 1.5:4");
      edit_first = static_cast<Index>(std::llround(from * fcm::motion::kFps));
      edit_last = static_cast<Index>(std::llround(to * fcm::motion::kFps)) - 1;
      if (edit_last >= edited.rows())
        throw UsageError("--edit-range " + r + ": ends after " + *a.edit + "'s " + fixed(edited.rows() / fcm::motion::kFps, 2) +
                         " s (" + std::to_string(edited.rows()) + " frames)");
    }
    if (edit_last - edit_first + 1 > model.max_frames())
      throw UsageError("--edit-range: " + std::to_string(edit_last - edit_first + 1) + " frames to edit, more than the model's " +
                       std::to_string(model.max_frames()) + " (" + fixed(model.max_frames() / fcm::motion::kFps, 2) +
                       " s); give a shorter --edit-range");
  }
  std::vector<fcm::motion::KeySpan> keys;
  if (!a.keyframes.empty()) {
    std::vector<std::pair<std::string, fcm::motion::KeySpan>> named;
    for (const std::string& arg : a.keyframes) {
      const KeyframeArg k = parse_keyframe(arg);
      Matrix<double> j = to_joints(read_motion(k.file, a.skeleton, std::nullopt));
      if (k.frame) {
        if (*k.frame >= j.rows())
          throw fcm::FormatError("--keyframe " + arg + ": " + k.file + " has " + std::to_string(j.rows()) +
                                 " frames, no frame " + std::to_string(*k.frame) + " (frames count from 0)");
        j = Matrix<double>(j.row(*k.frame));
      }
      const Index at = static_cast<Index>(std::llround(k.seconds * fcm::motion::kFps));
      if (at + j.rows() > frames)
        throw UsageError("--keyframe " + arg + ": its " + std::to_string(j.rows()) + " frame(s) at frame " + std::to_string(at) +
                         " end after the motion's " + std::to_string(frames) + " frames (" + fixed(frames / fcm::motion::kFps, 2) +
                         " s; give --seconds)");
      named.push_back({arg, {at, std::move(j)}});
    }
    std::stable_sort(named.begin(), named.end(), [](const auto& x, const auto& y) { return x.second.frame < y.second.frame; });
    for (size_t i = 1; i < named.size(); ++i) {
      const auto& [prev_arg, prev] = named[i - 1];
      if (named[i].second.frame < prev.frame + prev.joints.rows())
        throw UsageError("--keyframe " + named[i].first + " overlaps --keyframe " + prev_arg + " (frames [" +
                         std::to_string(prev.frame) + ", " + std::to_string(prev.frame + prev.joints.rows()) + "))");
    }
    for (auto& [arg, k] : named) keys.push_back(std::move(k));
  }
  Matrix<double> prefix;
  if (a.prefix) {
    prefix = to_joints(read_motion(*a.prefix, a.skeleton, std::nullopt));
    if (prefix.rows() < fcm::kMinPrefixFrames)
      throw fcm::FormatError("--prefix " + *a.prefix + ": has " + std::to_string(prefix.rows()) + " frames, at least " +
                             std::to_string(fcm::kMinPrefixFrames) + " are needed");
  }

  // A word outside the vocabulary would silently become <unk>: say which (not with --quiet: the result's
  // unknown_words has them), and refuse a prompt with none known.
  std::vector<std::string> texts{a.text};
  if (!a.segments.empty()) {
    texts.clear();
    for (const auto& sg : a.segments) texts.push_back(sg.first);
  }
  for (const std::string& text : texts) {
    if (const auto c = model.coverage(text)) {
      const std::string option = a.segments.empty() ? "--text" : "--segment '" + text + "'";
      if (c->knows_nothing()) throw UsageError(option + ": " + fcm::text::no_known_word_message(text, *c));
      if (!c->unknown.empty() && !a.quiet) {
        std::cerr << "flowcomotion: warning: the model does not know " << c->unknown_text()
                  << " (read as <unk>; it knows the words of its training captions, stage3/vocabulary.json)" << std::endl;
      }
    }
  }
  model.check_memory(a.batch, frames);
  std::vector<fcm::GenerateRequest> req;
  for (Index k = 0; k < a.batch; ++k) req.push_back({a.text, frames, a.seed + static_cast<std::uint64_t>(k)});
  fcm::GenerateOptions opt;
  opt.steps = a.steps;
  opt.cfg_scale = a.cfg;
  opt.feet.enabled = !a.raw_feet;
  opt.feet.smooth_sigma = a.smooth;
  ProgressBar bar(!a.quiet && ::isatty(STDERR_FILENO));
  opt.progress = [&bar](int done, int total) { bar(done, total); };
  std::vector<fcm::Generated> out;
  std::vector<fcm::MotionSegment> segments;
  for (size_t i = 0; i < a.segments.size(); ++i)
    segments.push_back({a.segments[i].first,
                        static_cast<Index>(std::llround(segment_seconds(i, a.segments[i]) * fcm::motion::kFps))});
  if (!segments.empty()) {
    for (const fcm::GenerateRequest& r : req) out.push_back(model.generate_sequence(segments, r.seed, opt, a.blend));
  } else if (a.prefix) {
    for (const fcm::GenerateRequest& r : req) out.push_back(model.continue_motion(prefix, r.text, r.frames, r.seed, opt, {a.blend, {}}));
  } else if (a.edit) {
    for (const fcm::GenerateRequest& r : req)
      out.push_back(model.edit(edited, edit_first, edit_last, edit_mask, r.text, r.seed, opt, a.blend));
  } else if (!keys.empty()) {
    for (const fcm::GenerateRequest& r : req) out.push_back(model.inbetween(keys, r.text, r.frames, r.seed, opt, {a.blend, true, {}}));
  } else {
    out = model.generate_batch(req, opt);
  }

  StagedOutputs staged;
  for (const std::string& o : a.out) {
    const std::string ext = lower_extension(o);
    for (Index k = 0; k < a.batch; ++k) {
      const fcm::Generated& g = out[static_cast<size_t>(k)];  // finite: Model::generate refuses a NaN
      const std::string file = a.batch > 1 ? numbered(o, k) : o;
      if (ext == ".npy") {
        staged.add(file, [&](const fs::path& p) {
          if (a.features)
            save_features_npy(p, g.features);
          else
            save_joints_npy(p, g.joints);
        });
      } else if (rig) {
        const fcm::motion::RetargetResult r = retarget_onto(*rig, g.joints, fcm::motion::kFps, 0.0);
        const std::string bytes = animated_output(file, r.bvh, rig->unit, rig->options.axes.transpose(), g.caption);
        staged.add(file, [bytes](const fs::path& p) { fcm::write_file_atomically(p, bytes); });
        if (!a.quiet && k == 0) std::cerr << "flowcomotion: " << file << ": " << describe_retarget(*rig, r) << std::endl;
      } else if (ext == ".bvh") {
        const std::string text = bvh_text(g.joints);
        staged.add(file, [&](const fs::path& p) { fcm::write_file_atomically(p, text); });
      } else if (ext == ".gltf" || ext == ".glb") {
        const std::string bytes = gltf_text(file, g.joints);
        staged.add(file, [bytes](const fs::path& p) { fcm::write_file_atomically(p, bytes); });
      } else {
        const std::string html = viewer_html(g.joints, g.caption, "flowcomotion: " + g.caption);
        staged.add(file, [&](const fs::path& p) { fcm::write_file_atomically(p, html); });
      }
    }
  }
  staged.commit();
  if (!a.quiet) {
    const fcm::GenerationTimes& t = out.front().seconds;
    const Index made = segments.empty() && !a.edit ? frames : out.front().frames;
    const std::string how = a.prefix ? " after the " + std::to_string(prefix.rows()) + " of --prefix"
                            : !keys.empty() ? " through " + std::to_string(keys.size()) + " keyframe(s)"
                            : a.edit ? ", frames " + std::to_string(edit_first) + "-" + std::to_string(edit_last) + " of --edit regenerated"
                            : segments.empty() ? std::string()
                                               : " in " + std::to_string(segments.size()) + " segments";
    std::cerr << "flowcomotion: " << a.batch << " x " << made << " frames (" << fixed(made / fcm::motion::kFps, 2)
              << " s" << how << ") with " << model.description() << " (" << fcm::kernel_name(model.kernel()) << " kernel, "
              << fcm::precision_name(model.precision()) << "); text encoding " << fixed(t.text, 3) << " s, sampling "
              << fixed(t.sampling, 3) << " s, decoding " << fixed(t.decoding, 3) << " s" << std::endl;
  }
}

}  // namespace

void add_generate(CLI::App& app) {
  auto a = std::make_shared<GenerateArgs>();
  CLI::App* cmd =
      app.add_subcommand("generate", "generate motions from text with a trained model; write .bvh, .npy, .html, .gltf or .glb");
  cmd->add_option("--text", a->text, "what the motion shows, e.g. \"a person walks forward, then turns left\"");
  cmd->add_option("--segment", a->segments,
                  "TEXT SECONDS: one part of a long motion (repeat, in order; instead of --text): each part "
                  "continues the last, without limit on the total length");
  CLI::Option* seconds =
      add_optional(*cmd, "--seconds", a->seconds, "length in seconds (20 fps; default 6, or the model's maximum)");
  seconds->excludes(add_optional(*cmd, "--frames", a->frames, "length in frames at 20 fps"));
  cmd->add_option("--seed", a->seed, "noise seed; --batch N uses seeds K .. K+N-1 (default 0)");
  add_sampler_options(*cmd, a->steps, a->solver);
  add_optional(*cmd, "--cfg", a->cfg, "classifier-free guidance scale >= 0 (default: the run's flow.cfg_scale)")
      ->check(CLI::NonNegativeNumber);
  add_model_option(*cmd, a->model);
  cmd->add_option("--batch", a->batch, "N samples as one batch; FILE.ext becomes FILE_0.ext .. FILE_{N-1}.ext")
      ->check(CLI::Range(Index(1), Index(4096)));
  cmd->add_option("--threads", a->threads, "threads per network evaluation (results depend only on this count)")
      ->check(CLI::Range(1, 256));
  add_precision_option(*cmd, a->precision);
  cmd->add_flag("--features", a->features, ".npy outputs hold the (T, 263) features instead of (T, 22, 3) joints");
  cmd->add_flag("--raw-feet", a->raw_feet,
                "joints as the decoder gives them, without the foot clean-up (planted toes locked, low steps lifted, "
                "feet on the floor; docs/control.md)");
  cmd->add_option("--smooth", a->smooth,
                  "with the foot clean-up: also smooth every joint over time by a Gaussian of SIGMA frames (default 0, off)")
      ->check(CLI::Range(0.0, 20.0));
  cmd->add_flag("--quiet", a->quiet, "no progress bar and no timings on stderr");
  cmd->add_option("--prefix", a->prefix, "continue this motion (.bvh with --skeleton, .npy joints or features); "
                  "--seconds / --frames are then the new part's length (default 3 s)");
  cmd->add_option("--keyframe", a->keyframes,
                  "FILE@SECONDS or FILE#FRAME@SECONDS: the motion passes through FILE's motion (or its frame FRAME) at "
                  "SECONDS, unchanged (repeat; .bvh with --skeleton, .npy joints or features; --seconds is the length)");
  cmd->add_option("--edit", a->edit,
                  "regenerate part of this motion (.bvh with --skeleton, .npy joints or features) to follow --text; "
                  "the rest is kept bit for bit");
  cmd->add_option("--edit-joints", a->edit_joints,
                  "with --edit: the joints to regenerate: upper (default), lower, arms, left_arm, right_arm, left_leg, "
                  "right_leg, head, SMPL-22 joint names or indices 1-21, comma-separated");
  cmd->add_option("--edit-range", a->edit_range, "with --edit: START:END, the seconds to regenerate (default: all of it)");
  add_skeleton_option(*cmd, a->skeleton);
  cmd->add_option("--blend", a->blend, "frames over which the new part is blended onto the prefix or the keyframes (default 8)")
      ->check(CLI::Range(Index(0), Index(200)));
  add_rig_options(*cmd, a->rig, false);
  cmd->add_option("--out", a->out, "output .bvh, .npy, .html, .gltf or .glb (repeat for several)")->required();
  cmd->callback([a] { run_generate(*a); });
}

}  // namespace fcm_cli
