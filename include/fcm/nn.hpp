// All neural-network layers. Each layer's contract is in docs/conventions.md.
#pragma once

#include "fcm/nn/activation.hpp"
#include "fcm/nn/attention.hpp"
#include "fcm/nn/conv1d.hpp"
#include "fcm/nn/dropout.hpp"
#include "fcm/nn/embedding.hpp"
#include "fcm/nn/gru.hpp"
#include "fcm/nn/linear.hpp"
#include "fcm/nn/loss.hpp"
#include "fcm/nn/mlp.hpp"
#include "fcm/nn/modulation.hpp"
#include "fcm/nn/norm.hpp"
#include "fcm/nn/pooling.hpp"
#include "fcm/nn/resample.hpp"
#include "fcm/nn/transformer.hpp"
