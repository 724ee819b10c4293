// Training of the representation (stages 1 and 2): configuration, the autoencoder model, the stage-1
// multi-view distillation, the trainer with checkpoints and bit-exact resume; stage 3 (the flow head); the
// T2M evaluator's contrastive training; data-parallel training's communicator interface (its MPI
// implementation, fcm/train/mpi.hpp, is not included: it needs MPI, the optional fcm::mpi target).
#pragma once

#include "fcm/train/autoencoder.hpp"
#include "fcm/train/config.hpp"
#include "fcm/train/data_parallel.hpp"
#include "fcm/train/distiller.hpp"
#include "fcm/train/evaluator.hpp"
#include "fcm/train/flow_head.hpp"
#include "fcm/train/flow_stage.hpp"
#include "fcm/train/trainer.hpp"
