// flowcomotion check-prompts [--model DIR] [--seeds N] [--solver ...] [--steps N] [--json FILE]
//
// Generates every case of fcm::eval::default_prompt_suite() (fcm/eval/prompts.hpp) with seeds 0 .. N-1
// (default 4) and prints the accuracy of each attribute (turn, hand, direction); --json also writes every
// outcome. Errors and --model as for generate (generate.cpp).
#include "common.hpp"

#include "fcm/eval/prompts.hpp"
#include "fcm/model.hpp"

#include <nlohmann/json.hpp>

#include <algorithm>
#include <iomanip>
#include <iostream>

namespace fcm_cli {
namespace {

namespace ev = fcm::eval;

struct CheckPromptsArgs {
  std::string model = FCM_DEFAULT_MODEL_DIR;
  Index seeds = 4;
  int steps = 0;
  std::string solver;
  int threads = 1;
  std::string json;
};

void run_check_prompts(const CheckPromptsArgs& a) {
  if (!a.json.empty()) check_output(a.json, {".json"}, "--json must be a .json file");
  fcm::AnyModel model = load_model(a.model, a.solver);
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
              << "/" << std::left << std::setw(4) << at.total << " " << fixed(at.accuracy(), 3) << "\n";
  std::cout << std::left << std::setw(11) << "all" << " " << std::right << std::setw(3) << rep.correct() << "/" << std::left
            << std::setw(4) << rep.total() << " " << fixed(rep.accuracy(), 3) << std::endl;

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
  write_text(a.json, j.dump(2) + "\n");
}

}  // namespace

void add_check_prompts(CLI::App& app) {
  auto a = std::make_shared<CheckPromptsArgs>();
  CLI::App* cmd = app.add_subcommand(
      "check-prompts", "score a trained model on kinematic prompt checks (turn side, waving hand, walking direction)");
  add_model_option(*cmd, a->model);
  cmd->add_option("--seeds", a->seeds, "samples per prompt, seeds 0 .. N-1 (default 4)")
      ->check(CLI::Range(Index(1), Index(1024)));
  add_sampler_options(*cmd, a->steps, a->solver);
  cmd->add_option("--threads", a->threads, "threads per network evaluation")->check(CLI::Range(1, 256));
  cmd->add_option("--json", a->json, "also write every outcome to this .json file");
  cmd->callback([a] { run_check_prompts(*a); });
}

}  // namespace fcm_cli
