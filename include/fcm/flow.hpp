// The flow head (§3.4, appendix E.3-E.4): the velocity network with Orbit / Nova blocks, ODE solvers, the
// flow-matching generator with classifier-free guidance, and the diffusion baseline of Table 4.
// docs/flow.md (network equations), docs/flow-sampling.md (generators).
#pragma once

#include "fcm/flow/blocks.hpp"
#include "fcm/flow/diffusion.hpp"
#include "fcm/flow/flow_matching.hpp"
#include "fcm/flow/solver.hpp"
#include "fcm/flow/transformer.hpp"
