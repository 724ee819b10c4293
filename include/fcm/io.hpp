// Serialisation: safetensors (F32/BF16 write; F32/BF16/F16/F64 read), module checkpoints, .npy, atomic files, SHA-256.
#pragma once

#include "fcm/io/atomic_file.hpp"
#include "fcm/io/checkpoint.hpp"
#include "fcm/io/npy.hpp"
#include "fcm/io/safetensors.hpp"
#include "fcm/io/sha256.hpp"
