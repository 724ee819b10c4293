// Datasets: the HumanML3D folder format and batching, the Bandai-Namco corpus with templated captions, and
// the on-disk feature cache; writing HumanML3D-format folders from BVH clips (prepare-dataset).
#pragma once

#include "fcm/data/bandai.hpp"
#include "fcm/data/cache.hpp"
#include "fcm/data/captions.hpp"
#include "fcm/data/clip_features.hpp"
#include "fcm/data/hash.hpp"
#include "fcm/data/humanml3d.hpp"
#include "fcm/data/prepare.hpp"
