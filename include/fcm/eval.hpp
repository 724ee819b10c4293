// Evaluation: reconstruction metrics of a trained representation (MPJPE, root trajectory, per-block feature
// error, codebook usage and perplexity).
#pragma once

#include "fcm/eval/reconstruction.hpp"
