// FlowHead and its configuration mappings moved to fcm/run/flow_head.hpp (namespace fcm::run), so that
// inference loads a head without including the trainers; these are the names they had here.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/run/flow_head.hpp"
#include "fcm/train/config.hpp"

namespace fcm::inline FCM_ABI::train {

using run::build_vocabulary, run::flow_matching_config, run::flow_transformer_config, run::FlowHead,
    run::word_encoder_config;

}  // namespace fcm::train
