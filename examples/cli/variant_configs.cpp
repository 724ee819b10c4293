// flowcomotion variants [--json]
// flowcomotion variants --config BASE --variant NAME [--seed S] --out FILE
//
// The paper's ablation variants (fcm::PaperVariants, include/fcm/variants.hpp): with no --config, their names
// and what each sets (representation, flow block, objective), one per line or as JSON; with --config, BASE's
// run configuration turned into variant NAME's (and seed S), written to FILE (JSON, atomically) for
// `flowcomotion train`. The experiment harness (scripts/experiments/ablations.sh) iterates this list, so a
// variant added to the C++ list is one the harness runs.
#include "common.hpp"

#include "fcm/io/atomic_file.hpp"
#include "fcm/run/config.hpp"
#include "fcm/variants.hpp"

#include <algorithm>
#include <iostream>
#include <optional>

namespace fcm_cli {
namespace {

struct VariantsArgs {
  std::string config, variant, out;
  std::optional<std::uint64_t> seed;
  bool json = false;
};

void run_variants(const VariantsArgs& a) {
  const std::vector<fcm::VariantInfo> all = fcm::variant_infos(fcm::PaperVariants{});
  if (a.config.empty()) {
    if (!a.variant.empty() || !a.out.empty() || a.seed) throw UsageError("--variant, --seed and --out need --config BASE");
    nlohmann::json j = nlohmann::json::array();
    for (const auto& v : all) {
      if (a.json)
        j.push_back({{"name", v.name}, {"representation", v.representation}, {"block", v.block}, {"objective", v.objective}});
      else
        std::cout << v.name << "\n";
    }
    if (a.json) std::cout << j.dump(2) << "\n";
    return;
  }
  if (a.variant.empty() || a.out.empty()) throw UsageError("--config needs --variant NAME and --out FILE");
  const auto it = std::find_if(all.begin(), all.end(), [&](const fcm::VariantInfo& v) { return v.name == a.variant; });
  if (it == all.end()) {
    std::vector<std::string> names;
    for (const auto& v : all) names.push_back(v.name);
    throw UsageError("--variant " + a.variant + ": not a variant (expected " + fcm::choices_text(names) + ")");
  }
  check_output(a.out, {".json"}, "the variant's config must be written to a .json file");
  fcm::run::TrainConfig cfg = it->config(fcm::run::load_config(a.config));
  if (a.seed) cfg.seed = *a.seed;
  fcm::run::validate(cfg);
  fcm::write_file_atomically(a.out, fcm::run::to_json(cfg).dump(2) + "\n");
  std::cout << "variants: wrote " << a.out << " (" << it->name << ", seed " << cfg.seed << ")\n";
}

}  // namespace

void add_variants(CLI::App& app) {
  auto a = std::make_shared<VariantsArgs>();
  CLI::App* cmd = app.add_subcommand("variants", "the paper's ablation variants, or one's run configuration from a base config");
  cmd->add_flag("--json", a->json, "list the variants as JSON");
  cmd->add_option("--config", a->config, "base run configuration (JSON) to turn into a variant's");
  cmd->add_option("--variant", a->variant, "the variant's name (flowcomotion variants lists them)");
  add_optional(*cmd, "--seed", a->seed, "the run's seed (default: the base config's)");
  cmd->add_option("--out", a->out, "where to write the variant's config (.json)");
  cmd->callback([a] { run_variants(*a); });
}

}  // namespace fcm_cli
