// Training of the representation (stages 1 and 2): configuration, the autoencoder model, the stage-1
// multi-view distillation, the trainer with checkpoints and bit-exact resume; stage 3 (the flow head); the
// T2M evaluator's contrastive training.
#pragma once

#include "fcm/train/autoencoder.hpp"
#include "fcm/train/config.hpp"
#include "fcm/train/distiller.hpp"
#include "fcm/train/evaluator.hpp"
#include "fcm/train/flow_head.hpp"
#include "fcm/train/flow_stage.hpp"
#include "fcm/train/trainer.hpp"
