// The token-latent representation: motion VAE encoder/decoder, multi-scale RVQ token branch, Gaussian latent
// branch, couplings, the Hybrid / LatentOnly / TokenOnly compositions (Table 3), multi-view distillation and
// the kinematic losses of stages 1 and 2. docs/repr.md describes each piece and its choices.
#pragma once

#include "fcm/repr/concepts.hpp"
#include "fcm/repr/coupling.hpp"
#include "fcm/repr/distill.hpp"
#include "fcm/repr/gaussian.hpp"
#include "fcm/repr/kinematic_loss.hpp"
#include "fcm/repr/quantizer.hpp"
#include "fcm/repr/representation.hpp"
#include "fcm/repr/vae.hpp"
