// flowcomotion: the command-line tool. One file per command, each registering itself with add_<command>:
//   convert        convert.cpp        a motion between BVH, SMPL-22 joints and HumanML3D features
//   view           view.cpp           a self-contained HTML viewer of a motion (or of several side by side)
//   retarget       retarget.cpp       a motion put on another skeleton (any BVH rig), as BVH, glTF or HTML
//   train          train.cpp          representation stages 1 and 2, the text encoder and flow head (stage 3)
//   reconstruct    reconstruct.cpp    a motion encoded and decoded by a trained run
//   evaluate       evaluate.cpp       reconstruction metrics of a trained run over a Bandai split, as JSON
//   generate       generate.cpp       motions from text with a trained run
//   check-prompts  check_prompts.cpp  a trained run scored on kinematic prompt checks
//   prepare-dataset prepare_dataset.cpp a HumanML3D-format dataset folder from BVH clips with captions
//   train-evaluator evaluation.cpp    the T2M text-motion evaluator trained on a HumanML3D-format root
//   evaluate-generation evaluation.cpp FID, R-precision, MM-Dist, Diversity, MModality of generated motions
// What they share (motion inputs and outputs, options, run directories) is declared in common.hpp.
//
// A build configured with -DFCM_TOOL_GENERATE_ONLY=ON (scripts/demo.sh) has convert, view, retarget and generate only: it
// compiles in half the time of the whole tool (docs/benchmarks.md, "Time to the first motion").
//
// Exit status: 0 success; 1 bad input data or a file that cannot be read or written; 2 bad usage (unknown
// option or value, missing argument, an option that does not apply to the input). Every failure prints
// exactly one line, "flowcomotion: error: ...", on stderr. Every output is written atomically (a temporary
// file in OUT's directory renamed over OUT), so a failure never leaves OUT behind, nor a partial or
// temporary file, and an existing OUT keeps its old contents.
#include "common.hpp"

#include <algorithm>
#include <csignal>
#include <exception>
#include <iostream>
#include <new>
#include <string_view>

#ifndef FCM_TOOL_VERSION
#define FCM_TOOL_VERSION "0.1.0"
#endif

namespace fcm_cli {
void add_prepare_dataset(CLI::App& app);  // prepare_dataset.cpp (declared here: common.hpp lists the others)
void add_train_evaluator(CLI::App& app);      // evaluation.cpp
void add_variants(CLI::App& app);             // variant_configs.cpp
void add_evaluate_generation(CLI::App& app);  // evaluation.cpp
}  // namespace fcm_cli

namespace {

#ifdef FCM_TOOL_GENERATE_ONLY
// The commands a generate-only build leaves out, to name them when asked for.
constexpr const char* kLeftOutCommands[] = {"train", "reconstruct", "evaluate", "check-prompts", "prepare-dataset",
                                            "train-evaluator", "evaluate-generation", "variants"};
#endif

// One line, whatever the message holds.
std::string one_line(std::string s) {
  for (char& c : s)
    if (c == '\n' || c == '\r') c = ' ';
  while (!s.empty() && s.back() == ' ') s.pop_back();
  return s;
}

int fail(const std::string& message, int code) {
  std::cerr << "flowcomotion: error: " << one_line(message) << std::endl;
  return code;
}

}  // namespace

int main(int argc, char** argv) {
  // A file-size limit (ulimit -f, or a quota that signals) must fail the write with EFBIG, which every writer
  // reports as an error naming the file, instead of killing the process between two files of a checkpoint.
  std::signal(SIGXFSZ, SIG_IGN);
  CLI::App app{"flowcomotion: convert motions between BVH, SMPL-22 joints and HumanML3D features, view them, train the "
               "motion representation and reconstruct motions with it",
               "flowcomotion"};
  app.set_version_flag("--version", std::string("flowcomotion ") + FCM_TOOL_VERSION);
  app.require_subcommand(1);
  app.footer(
      "Inputs: IN.bvh (needs --skeleton), IN.npy of shape (T, 22, 3) (SMPL-22 joints, metres, Y up, 20 fps) or\n"
      "(T, 263) (HumanML3D features). Exit status: 0 ok, 1 bad data or I/O, 2 bad usage. Outputs are written\n"
      "atomically: on failure nothing is created and an existing OUT is left as it was.");
  for (void (*add)(CLI::App&) : {fcm_cli::add_convert, fcm_cli::add_view, fcm_cli::add_retarget, fcm_cli::add_generate,
#ifndef FCM_TOOL_GENERATE_ONLY
                                 fcm_cli::add_train, fcm_cli::add_reconstruct, fcm_cli::add_evaluate,
                                 fcm_cli::add_check_prompts, fcm_cli::add_prepare_dataset, fcm_cli::add_train_evaluator,
                                 fcm_cli::add_evaluate_generation, fcm_cli::add_variants
#endif
       })
    add(app);
  const std::vector<CLI::App*> commands = app.get_subcommands([](CLI::App*) { return true; });

  // CLI11 would call an unknown command "A subcommand is required"; name it instead.
  const auto is_command = [&](const std::string& word) {
    return std::any_of(commands.begin(), commands.end(), [&](const CLI::App* c) { return c->get_name() == word; });
  };
  if (argc > 1 && argv[1][0] != '-' && !is_command(argv[1])) {
#ifdef FCM_TOOL_GENERATE_ONLY
    for (const char* left_out : kLeftOutCommands)
      if (std::string_view(argv[1]) == left_out)
        return fail("command '" + std::string(argv[1]) + "' is not in this build of flowcomotion, which has generate, "
                    "convert and view only (configured with -DFCM_TOOL_GENERATE_ONLY=ON, as scripts/demo.sh does); "
                    "for every command: cmake --preset default && cmake --build --preset default --target flowcomotion",
                    2);
#endif
    std::string names;
    for (size_t i = 0; i < commands.size(); ++i)
      names += (i == 0 ? "" : i + 1 == commands.size() ? " or " : ", ") + commands[i]->get_name();
    return fail("unknown command '" + std::string(argv[1]) + "' (expected " + names + "; see flowcomotion --help)", 2);
  }
  // Each command runs as its subcommand's callback, inside parse().
  try {
    app.parse(argc, argv);
  } catch (const CLI::CallForHelp& e) {
    return app.exit(e);
  } catch (const CLI::CallForAllHelp& e) {
    return app.exit(e);
  } catch (const CLI::CallForVersion& e) {
    return app.exit(e);
  } catch (const CLI::ParseError& e) {
    std::string help = "flowcomotion --help";
    const auto parsed = std::find_if(commands.begin(), commands.end(), [](const CLI::App* c) { return c->parsed(); });
    if (parsed != commands.end()) help = "flowcomotion " + (*parsed)->get_name() + " --help";
    return fail(std::string(e.what()) + " (see " + help + ")", 2);
  } catch (const fcm_cli::UsageError& e) {
    return fail(e.what(), 2);
  } catch (const fcm_cli::SilentFailure&) {
    return 1;
  } catch (const std::bad_alloc&) {
    return fail("out of memory", 1);
  } catch (const std::exception& e) {
    return fail(e.what(), 1);
  }
  return 0;
}
