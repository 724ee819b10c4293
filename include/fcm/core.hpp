// Tensors, parameters, the module visitor and the seeded random source.
#pragma once

#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
