// What each translation unit of the ABI test reports about the fcm it was compiled against. Internal linkage
// on purpose: each unit must run its own copy, built with its own flags.
#pragma once

#include "fcm/core/parallel.hpp"
#include "fcm/nn/linear.hpp"

#include <atomic>
#include <string>
#include <typeinfo>

struct TuReport {
  const char* abi;
  const char* fork_join_type;
  double linear_sum;
  int split_ranges;
};

TuReport other_tu_report();  // mix_other.cpp

namespace {

TuReport report_of_this_tu() {
  fcm::Linear<double> lin(fcm::LinearConfig{4, 3, true});
  int next = 0;
  lin.visit_parameters([&](const std::string&, fcm::Parameter<double>& p) {
    for (fcm::Index i = 0; i < p.value.size(); ++i) p.value.data()[i] = 0.01 * ++next;
  });
  const fcm::Matrix<double> x = fcm::Matrix<double>::Constant(2, 4, 0.5);
  fcm::Matrix<double> y;
  lin.forward_into(x, y);
  std::atomic<int> ranges = 0;
  fcm::ForkJoin(2).split(8, [&](fcm::Index, fcm::Index, int) { ++ranges; });
  return {fcm::abi_name, typeid(fcm::ForkJoin).name(), y.sum(), ranges.load()};
}

}  // namespace
