// The smallest complete three-stage configuration (autoencoder, representation, flow head with its word
// encoder) that the stage-3 and Model tests train or write; each test sets what it is about on top.
#pragma once

#include "fcm/train/config.hpp"

namespace fcm::test {

inline train::TrainConfig tiny_three_stage_config() {
  train::TrainConfig c;
  c.seed = 5;
  c.model.d_model = 16;
  c.model.layers = 1;
  c.model.heads = 2;
  c.model.mlp_hidden = 32;
  c.model.max_latent_len = 32;
  c.model.token_dim = 8;
  c.model.latent_dim = 8;
  c.model.codebook_size = 32;
  c.model.scales = {4, 2, 1};
  c.flow.d_model = 32;
  c.flow.depth = 2;
  c.flow.heads = 4;
  c.flow.mlp_ratio = 2;
  c.flow.text.dim = 16;
  c.flow.text.layers = 1;
  c.flow.text.heads = 2;
  return c;
}

}  // namespace fcm::test
