// Exponential moving average of a module's parameters: a shadow copy keyed by hierarchical name,
//     shadow <- d shadow + (1 - d) param,
// that can be copied into a module of the same structure (the distillation teacher, an evaluation model)
// or swapped with the live parameters for evaluation and swapped back.
//
// Every parameter has a shadow, so copy_to reproduces the whole model; a frozen parameter's shadow is kept
// equal to its value (copied, not averaged, so it is bit-exact) since nothing trains it.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/tensor.hpp"

#include <cstdint>
#include <map>
#include <string>
#include <unordered_set>

namespace fcm::inline FCM_ABI {

template <class T>
class Ema {
 public:
  explicit Ema(double decay = 0.999) { set_decay(decay); }

  // shadow = the module's current values (discarding what was there).
  template <class M>
  void reset(M& module) {
    shadow_.clear();
    updates_ = 0;
    for_each_parameter<T>(module, [&](const std::string& name, Parameter<T>& p) {
      if (!shadow_.emplace(name, p.value).second) throw duplicate("reset", name);
    });
  }

  // One averaging step with decay(). A parameter without a shadow yet starts from its current value.
  template <class M>
  void update(M& module) {
    update(module, decay_);
  }
  // With a per-step decay (e.g. DINO's cosine teacher momentum schedule).
  template <class M>
  void update(M& module, double decay) {
    check_decay(decay);
    const T d = static_cast<T>(decay), one_minus_d = static_cast<T>(1.0 - decay);
    std::unordered_set<std::string> seen;
    for_each_parameter<T>(module, [&](const std::string& name, Parameter<T>& p) {
      if (!seen.insert(name).second) throw duplicate("update", name);
      auto [it, fresh] = shadow_.try_emplace(name, p.value);
      if (fresh) return;
      check_shape("update", name, it->second, p.value);
      if (p.trainable)
        it->second = it->second * d + p.value * one_minus_d;
      else
        it->second = p.value;
    });
    ++updates_;
  }

  // module's values = shadow, for every parameter of module (prefix + name is looked up, so a sub-tree of
  // the averaged model can be filled too). Every parameter must have a shadow of its shape.
  template <class M>
  void copy_to(M& module, const std::string& prefix = "") const {
    for_each_parameter<T>(module, [&](const std::string& name, Parameter<T>& p) {
      p.value = find("copy_to", prefix + name, p.value);
    });
  }

  // Exchanges the module's values with the shadow: evaluate with the average, then swap again to go back.
  template <class M>
  void swap(M& module) {
    for_each_parameter<T>(module, [&](const std::string& name, Parameter<T>& p) {
      auto it = shadow_.find(name);
      if (it == shadow_.end()) throw missing("swap", name);
      check_shape("swap", name, it->second, p.value);
      it->second.swap(p.value);
    });
  }

  double decay() const { return decay_; }
  void set_decay(double decay) {
    check_decay(decay);
    decay_ = decay;
  }
  std::int64_t updates() const { return updates_; }
  void set_updates(std::int64_t n) { updates_ = n; }

  // The shadow by hierarchical name, for checkpoints.
  const std::map<std::string, Matrix<T>>& shadow() const { return shadow_; }
  std::map<std::string, Matrix<T>>& shadow() { return shadow_; }

 private:
  static void check_decay(double decay) {
    if (!(decay >= 0.0 && decay <= 1.0)) throw ShapeError("Ema: decay must be in [0, 1], got " + std::to_string(decay));
  }
  static ShapeError duplicate(const char* where, const std::string& name) {
    return ShapeError(std::string("Ema.") + where + ": two parameters are named '" + name +
                      "'; the shadow is keyed by name, so names must be unique");
  }
  static ShapeError missing(const char* where, const std::string& name) {
    return ShapeError(std::string("Ema.") + where + ": no shadow for parameter '" + name +
                      "' (call reset() or update() on the averaged model first)");
  }
  static void check_shape(const char* where, const std::string& name, const Matrix<T>& shadow,
                          const Matrix<T>& value) {
    if (shadow.rows() != value.rows() || shadow.cols() != value.cols())
      throw ShapeError(std::string("Ema.") + where + ": shadow of '" + name + "' is " + shape_of(shadow) +
                       " but the parameter is " + shape_of(value));
  }
  const Matrix<T>& find(const char* where, const std::string& name, const Matrix<T>& value) const {
    auto it = shadow_.find(name);
    if (it == shadow_.end()) throw missing(where, name);
    check_shape(where, name, it->second, value);
    return it->second;
  }

  double decay_ = 0.999;
  std::map<std::string, Matrix<T>> shadow_;
  std::int64_t updates_ = 0;
};

}  // namespace fcm
