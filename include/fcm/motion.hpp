// Motion: the SMPL-22 skeleton, quaternions and 6D rotations, the HumanML3D 263-d features (both ways, and
// differentiable features -> joints), and BVH in and out.
#pragma once

#include "fcm/motion/bvh.hpp"
#include "fcm/motion/bvh_export.hpp"
#include "fcm/motion/bvh_map.hpp"
#include "fcm/motion/edit.hpp"
#include "fcm/motion/facing.hpp"
#include "fcm/motion/foot_contact.hpp"
#include "fcm/motion/gltf_export.hpp"
#include "fcm/motion/features.hpp"
#include "fcm/motion/quaternion.hpp"
#include "fcm/motion/recover.hpp"
#include "fcm/motion/retarget.hpp"
#include "fcm/motion/rig_map_json.hpp"
#include "fcm/motion/skeleton.hpp"
#include "fcm/motion/stitch.hpp"
