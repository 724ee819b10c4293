// FlowCoMotion in C++: the umbrella header. Including the area headers (fcm/core.hpp, fcm/nn.hpp, ...)
// instead keeps compile times down for translation units that need less.
#pragma once

#include "fcm/core/abi.hpp"  // FCM_VERSION_MAJOR / _MINOR / _PATCH
#include "fcm/core.hpp"
#include "fcm/data.hpp"
#include "fcm/eval.hpp"
#include "fcm/flow.hpp"
#include "fcm/io.hpp"
#include "fcm/model.hpp"
#include "fcm/motion.hpp"
#include "fcm/nn.hpp"
#include "fcm/optim.hpp"
#include "fcm/repr.hpp"
#include "fcm/text.hpp"
#include "fcm/train.hpp"
#include "fcm/viz/html_viewer.hpp"
