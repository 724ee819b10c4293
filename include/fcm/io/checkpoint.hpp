// Checkpoints: a module tree's parameters, or any name -> matrix map (optimiser state), in safetensors.
//
// A module is saved under its hierarchical parameter names (named_parameters: "fc1.weight", ...) with each
// Parameter's logical shape (a bias is [N], a Conv1d weight [out, in, k]), so the file reads like a PyTorch
// state_dict. Loading is strict and all-or-nothing: every parameter must be present with exactly its
// logical shape and only finite values, and (unless allowed) the file must hold nothing else; any violation
// is a FormatError naming the file and the tensor, raised before the module is modified.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/io/safetensors.hpp"

#include <filesystem>
#include <map>
#include <set>
#include <string>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI {

struct ModuleSaveOptions {
  DType dtype = DType::F32;  // F32, F64 or BF16
  std::map<std::string, std::string> metadata;
};

struct ModuleLoadOptions {
  bool allow_unexpected = false;  // ignore tensors the module has no parameter for (e.g. a larger model's)
};

namespace detail {

inline std::string checkpoint_where(const std::filesystem::path& path) { return "checkpoint '" + path.string() + "': "; }

inline std::string name_list(const std::vector<std::string>& names, size_t max = 5) {
  std::string s;
  for (size_t i = 0; i < names.size() && i < max; ++i) s += (i ? ", '" : "'") + names[i] + "'";
  if (names.size() > max) s += ", ... (" + std::to_string(names.size()) + " in all)";
  return s;
}

// NaN/inf are never valid parameter or optimiser values; checking the decoded values also catches a
// float that overflowed on the way to BF16 (or a double on the way to float).
template <class T>
void require_finite(const std::string& where, const std::string& name, const Matrix<T>& m,
                    const std::vector<Index>& shape, const std::string& verb) {
  const Index bad = first_nonfinite(m.data(), m.size());
  if (bad >= 0)
    throw FormatError(where + "tensor '" + name + "' " + verb + " a non-finite value (" +
                      nonfinite_name(static_cast<double>(m.data()[bad])) + ") at index " + index_string(bad, shape) +
                      " of shape " + dims_string(shape));
}

template <class T, class M>
std::vector<std::pair<std::string, Parameter<T>*>> unique_parameters(M& module, const std::string& what) {
  auto params = named_parameters<T>(module);
  std::set<std::string> seen;
  for (const auto& [n, p] : params) {
    if (!seen.insert(n).second)
      throw ConfigError(what + ": the module has two parameters named '" + n + "'");
    if (shape_numel(p->shape) != p->value.size())
      throw ShapeError(what + ": parameter '" + n + "' has logical shape " + dims_string(p->shape) +
                       " but a value of shape " + shape_of(p->value));
  }
  return params;
}

}  // namespace detail

// Writes every parameter of the module tree (values only; gradients are not state).
template <class T, class M>
void save_module(const std::filesystem::path& path, M& module, const ModuleSaveOptions& opt = {}) {
  const std::string where = detail::checkpoint_where(path);
  SafetensorsFile file;
  file.metadata = opt.metadata;
  for (auto& [name, p] : detail::unique_parameters<T>(module, "save_module '" + path.string() + "'")) {
    TensorBytes t = TensorBytes::encode(p->value.data(), p->shape, opt.dtype);
    detail::require_finite(where, name, t.template matrix<T>(p->value.rows(), p->value.cols()), p->shape,
                           "would be written with");
    file.tensors.emplace(name, std::move(t));
  }
  write_safetensors(path, file);
}

// Sets every parameter of the module from the file; returns the file's metadata. On any error the module
// is left unchanged.
template <class T, class M>
std::map<std::string, std::string> load_module(const std::filesystem::path& path, M& module,
                                               const ModuleLoadOptions& opt = {}) {
  const std::string where = detail::checkpoint_where(path);
  SafetensorsFile file = read_safetensors(path);
  auto params = detail::unique_parameters<T>(module, "load_module '" + path.string() + "'");

  std::vector<std::string> missing, unexpected;
  std::set<std::string> wanted;
  for (const auto& [name, p] : params) {
    wanted.insert(name);
    if (!file.tensors.count(name)) missing.push_back(name);
  }
  if (!missing.empty())
    throw FormatError(where + "tensor '" + missing.front() + "' is missing (the module has " +
                      std::to_string(params.size()) + " parameters; missing: " + detail::name_list(missing) + ")");
  for (const auto& [name, t] : file.tensors)
    if (!wanted.count(name)) unexpected.push_back(name);
  if (!unexpected.empty() && !opt.allow_unexpected)
    throw FormatError(where + "tensor '" + unexpected.front() +
                      "' is not a parameter of the module (unexpected: " + detail::name_list(unexpected) +
                      "; pass allow_unexpected to ignore them)");

  std::vector<Matrix<T>> values;
  values.reserve(params.size());
  for (const auto& [name, p] : params) {
    const TensorBytes& t = file.tensors.at(name);
    if (t.shape != p->shape)
      throw FormatError(where + "tensor '" + name + "' has shape " + detail::dims_string(t.shape) +
                        " but the module's parameter has shape " + detail::dims_string(p->shape));
    values.push_back(t.template matrix<T>(p->value.rows(), p->value.cols()));
    detail::require_finite(where, name, values.back(), t.shape, "holds");
  }
  for (size_t i = 0; i < params.size(); ++i) params[i].second->value = std::move(values[i]);
  return file.metadata;
}

// ---- name -> matrix maps ---------------------------------------------------------------------------------

template <class T>
struct TensorMap {
  std::map<std::string, Matrix<T>> tensors;
  std::map<std::string, std::string> metadata;
};

// Each matrix is stored as [rows, cols]. Non-finite values are refused unless allowed.
template <class T>
void save_tensors(const std::filesystem::path& path, const std::map<std::string, Matrix<T>>& tensors,
                  const std::map<std::string, std::string>& metadata = {}, DType dtype = DType::F32,
                  bool allow_nonfinite = false) {
  const std::string where = detail::checkpoint_where(path);
  SafetensorsFile file;
  file.metadata = metadata;
  for (const auto& [name, m] : tensors) {
    TensorBytes t = TensorBytes::from_matrix(m, dtype);
    if (!allow_nonfinite) detail::require_finite(where, name, t.template matrix<T>(m.rows(), m.cols()), t.shape, "would be written with");
    file.tensors.emplace(name, std::move(t));
  }
  write_safetensors(path, file);
}

// Every tensor of the file as a matrix in the Parameter layout: [d0, d1*...*dk]; a 1-d [N] is [1, N] and a
// scalar [1, 1], so a 2-d tensor comes back as it was saved.
template <class T>
TensorMap<T> load_tensors(const std::filesystem::path& path, bool allow_nonfinite = false) {
  const std::string where = detail::checkpoint_where(path);
  SafetensorsFile file = read_safetensors(path);
  TensorMap<T> out;
  out.metadata = std::move(file.metadata);
  for (const auto& [name, t] : file.tensors) {
    const Index rows = t.shape.size() <= 1 ? 1 : t.shape[0];
    Index cols = 1;
    for (size_t i = t.shape.size() <= 1 ? 0 : 1; i < t.shape.size(); ++i) cols *= t.shape[i];
    Matrix<T> m = t.template matrix<T>(rows, cols);
    if (!allow_nonfinite) detail::require_finite(where, name, m, t.shape, "holds");
    out.tensors.emplace(name, std::move(m));
  }
  return out;
}

}  // namespace fcm
