// Evaluation: reconstruction metrics of a trained representation (MPJPE, root trajectory, per-block feature
// error, codebook usage and perplexity) and kinematic prompt checks of generated motions (turn side, waving
// hand, walking direction).
#pragma once

#include "fcm/eval/metrics.hpp"
#include "fcm/eval/prompts.hpp"
#include "fcm/eval/reconstruction.hpp"
#include "fcm/eval/t2m_evaluator.hpp"
