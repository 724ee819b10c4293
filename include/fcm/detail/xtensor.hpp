// The one place the library includes xtensor. Only fcm headers may include this file (they define
// FCM_DETAIL_XTENSOR_ALLOWED first): xtensor is an implementation detail of fcm's .npy I/O, not part of the
// API, so no public signature mentions an xtensor type and the dependency can be replaced in one place.
#pragma once

#ifndef FCM_DETAIL_XTENSOR_ALLOWED
#error "fcm/detail/xtensor.hpp is internal: include <fcm/io/npy.hpp> (or <xtensor/...> directly) instead"
#endif

// xtensor is not warning-clean under the flags fcm builds with; its warnings are not ours to fix.
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wpedantic"
#pragma GCC diagnostic ignored "-Wshadow"
#pragma GCC diagnostic ignored "-Wconversion"
#pragma GCC diagnostic ignored "-Wsign-conversion"
#pragma GCC diagnostic ignored "-Wsign-compare"
#pragma GCC diagnostic ignored "-Wunused-parameter"
#pragma GCC diagnostic ignored "-Wunused-variable"
#pragma GCC diagnostic ignored "-Wdeprecated-declarations"
#pragma GCC diagnostic ignored "-Wold-style-cast"
#pragma GCC diagnostic ignored "-Wcast-qual"
#pragma GCC diagnostic ignored "-Wnull-dereference"
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"
#pragma GCC diagnostic ignored "-Wuseless-cast"
#endif

#include <xtensor/xadapt.hpp>
#include <xtensor/xarray.hpp>
#include <xtensor/xnpy.hpp>

#pragma GCC diagnostic pop
