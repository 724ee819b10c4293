// Training of the representation (stages 1 and 2): configuration, the autoencoder model, the trainer with
// checkpoints and bit-exact resume.
#pragma once

#include "fcm/train/autoencoder.hpp"
#include "fcm/train/config.hpp"
#include "fcm/train/trainer.hpp"
