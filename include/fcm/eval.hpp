// Evaluation: the generation metrics of Guo et al. 2022 (FID, R-precision, MM-Dist, Diversity, MModality)
// on the T2M evaluator's embeddings, physical metrics (foot skating, floor penetration, jerk), reconstruction
// metrics of a trained representation (MPJPE, root trajectory, per-block feature error, codebook usage and
// perplexity) and kinematic prompt checks of generated motions (turn side, waving hand, walking direction).
#pragma once

#include "fcm/eval/metrics.hpp"
#include "fcm/eval/prompts.hpp"
#include "fcm/eval/reconstruction.hpp"
#include "fcm/eval/t2m_evaluator.hpp"
