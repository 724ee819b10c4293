// Optimisation: AdamW, the warmup + cosine schedule, global gradient-norm clipping, EMA of parameters.
#pragma once

#include "fcm/optim/adamw.hpp"
#include "fcm/optim/clip.hpp"
#include "fcm/optim/ema.hpp"
#include "fcm/optim/schedule.hpp"
