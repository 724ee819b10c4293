// The model of a run directory, for generate, check-prompts and evaluate-generation. Loading picks one of the
// 40 model types fcm::AnyModel knows, so this is the one file that instantiates them all: about two thirds of
// what generating costs to compile, in a translation unit of its own so that it builds beside the commands'
// (examples/CMakeLists.txt). Splitting it further (one representation per file) was measured slower on two
// cores: the flow head and the solvers, most of the work, are shared by every representation.
#include "common.hpp"

#include "fcm/model.hpp"

namespace fcm_cli {

void set_precision(fcm::AnyModel& model, const std::string& precision) {
  try {
    model.set_precision(fcm::parse_precision(precision, "--precision"));
  } catch (const fcm::ConfigError& e) {
    throw UsageError("--precision " + precision + ": " + e.what());
  }
}

fcm::AnyModel load_model(const std::string& dir, const std::string& solver) {
  // A model directory that does not exist is a usage error; one that exists but is broken is bad data.
  std::error_code ec;
  if (!fs::is_directory(dir, ec))
    throw UsageError("--model " + dir + ": not a directory (a run directory written by flowcomotion train)");
  // --solver chooses among ODE solvers: a head trained for another objective samples with its own sampler.
  if (!solver.empty()) {
    std::string objective;
    try {
      objective = fcm::run::load_configs(dir).stage3.flow.objective;
    } catch (const fcm::Error&) {
      // a broken directory is reported by AnyModel::load below, by the file at fault
    }
    if (!objective.empty() && objective != fcm::run::name_of<fcm::FlowMatching<fcm::Euler<float>>>())
      throw UsageError("--solver " + solver + ": the model in " + dir + " was trained for " + objective +
                       ", which samples with its own sampler (stage3/config.json flow.diffusion.sampler), "
                       "not an ODE solver");
  }
  try {
    return fcm::AnyModel::load(dir, solver);
  } catch (const fcm::IoError& e) {
    throw fcm::FormatError(std::string("--model: ") + e.what());  // a file of the run is missing: bad data
  }
}

}  // namespace fcm_cli
