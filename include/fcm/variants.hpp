// The paper's ablations as one compile-time list of model types: what the experiment harness
// (scripts/experiments/ablations.sh, through `flowcomotion variants`) trains and evaluates. Adding a variant
// is one line here: its name and its config overrides come from the types' component names.
//
//   hybrid-orbit-flow_matching      the paper's model (Tables 1, 3 and 4)
//   latent-orbit-flow_matching      Table 3 "Latent", Table 4 "Latent + Flow Matching"
//   token-orbit-flow_matching       Table 3 "Token" (VQ only)
//   concat-orbit-flow_matching      the coupling: z = [z_q | z_c] instead of the residual MLP
//   hybrid-nova-flow_matching       the other flow block (Tables 1 and 2: Nova vs Orbit)
//   hybrid-orbit-diffusion          Table 4 "Hybrid + Diffusion"
//   latent-orbit-diffusion          Table 4 "Latent + Diffusion"
//
// The solver is not part of a variant: every ODE solver samples the same flow-matching head, so the solver
// rows of a speed-quality curve are evaluations of one trained variant (scripts/experiments/solvers.sh).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/model.hpp"
#include "fcm/run/components.hpp"
#include "fcm/run/config.hpp"

#include <string>
#include <vector>

namespace fcm::inline FCM_ABI {

using PaperVariants = run::TypeList<PaperOrbit, LatentOnlyOrbit, TokenOnlyOrbit, ConcatOrbit, PaperNova,
                                    DiffusionOrbit, LatentOnlyDiffusionOrbit>;

// "hybrid-orbit-flow_matching": representation, block and objective names joined.
template <class M>
std::string variant_name() {
  return std::string(run::name_of<typename M::Repr>()) + "-" + std::string(run::name_of<typename M::BlockType>()) +
         "-" + std::string(run::name_of<typename M::GeneratorType>());
}

// The run configuration of variant M: `base` with its representation, flow block and objective.
template <class M>
run::TrainConfig variant_config(run::TrainConfig base) {
  base.representation = std::string(run::name_of<typename M::Repr>());
  base.flow.block = std::string(run::name_of<typename M::BlockType>());
  base.flow.objective = std::string(run::name_of<typename M::GeneratorType>());
  return base;
}

struct VariantInfo {
  std::string name, representation, block, objective;
  run::TrainConfig (*config)(run::TrainConfig base);
};

// Every variant of List (a run::TypeList of Model types), in order.
template <class... M>
std::vector<VariantInfo> variant_infos(run::TypeList<M...>) {
  return {VariantInfo{variant_name<M>(), std::string(run::name_of<typename M::Repr>()),
                      std::string(run::name_of<typename M::BlockType>()),
                      std::string(run::name_of<typename M::GeneratorType>()), &variant_config<M>}...};
}

}  // namespace fcm
