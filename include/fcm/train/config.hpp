// The run configuration moved to fcm/run/config.hpp (namespace fcm::run), so that inference reads a run
// without including the trainers; these are the names it had here.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/run/config.hpp"

namespace fcm::inline FCM_ABI::train {

using run::DataConfig, run::DiffusionStageConfig, run::DistillConfig, run::FlowStageConfig, run::LogConfig,
    run::LossConfig, run::ModelConfig, run::OptimConfig, run::TextModelConfig,
    run::TrainConfig;
using run::load_config, run::parse_config, run::parse_config_text, run::to_json, run::to_string, run::validate;

}  // namespace fcm::train
