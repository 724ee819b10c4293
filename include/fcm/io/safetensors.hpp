// The safetensors format (https://github.com/huggingface/safetensors): read and write, strictly validated.
//
// Layout: an 8-byte little-endian u64 N, N bytes of JSON header, then the data buffer. The header maps each
// tensor name to {"dtype", "shape", "data_offsets": [begin, end]} (offsets into the data buffer) and may hold
// "__metadata__": {string: string}. Values are little-endian, row-major.
//
// Reading rejects, with a FormatError naming the file, the tensor and what was expected: a file too short
// for the length field; a header length beyond the file or above 100 MB; a header that is not a JSON object;
// duplicate keys (nlohmann would silently keep the last one, so they are detected during the parse); an
// entry that is not exactly {dtype, shape, data_offsets} of the right JSON types; an unsupported dtype;
// negative or non-integer dims; a shape whose byte size differs from the offsets' span; begin > end; an end
// beyond the buffer; and tensors that overlap, leave gaps or leave trailing bytes. Like the reference
// implementation's validator, the tensors must tile the data buffer exactly, so gaps are errors too.
//
// Writing follows the reference writer: "__metadata__" first, tensors sorted by name with their data in the
// same order, the header padded with spaces to a multiple of 8 bytes so the data buffer is 8-byte aligned;
// the file goes through AtomicFile, so nothing half-written ever appears at the destination.
//
// Dtypes: F32, F64, BF16 are read and written; F16 is read only. BF16 is written by rounding to nearest,
// ties to even, from float or (in one rounding, not via float) from double; NaN stays NaN, overflow gives inf.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/io/atomic_file.hpp"

#include <nlohmann/json.hpp>

#include <algorithm>
#include <bit>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <map>
#include <optional>
#include <set>
#include <string>
#include <string_view>
#include <type_traits>
#include <vector>

namespace fcm::inline FCM_ABI {

static_assert(std::endian::native == std::endian::little,
              "fcm's file formats are little-endian and the readers copy bytes as they are");

enum class DType { F16, BF16, F32, F64 };

inline const char* dtype_name(DType d) {
  switch (d) {
    case DType::F16: return "F16";
    case DType::BF16: return "BF16";
    case DType::F32: return "F32";
    case DType::F64: return "F64";
  }
  return "?";
}
inline size_t dtype_size(DType d) { return d == DType::F64 ? 8 : d == DType::F32 ? 4 : 2; }
inline std::optional<DType> parse_dtype(std::string_view s) {
  for (DType d : {DType::F16, DType::BF16, DType::F32, DType::F64})
    if (s == dtype_name(d)) return d;
  return std::nullopt;
}

// ---- 16-bit float conversions ------------------------------------------------------------------------

inline float bf16_to_float(std::uint16_t h) { return std::bit_cast<float>(static_cast<std::uint32_t>(h) << 16); }

// Round to nearest, ties to even. NaN keeps its sign and is forced quiet (so a payload living only in the
// dropped bits cannot turn it into inf).
inline std::uint16_t float_to_bf16(float f) {
  std::uint32_t u = std::bit_cast<std::uint32_t>(f);
  if ((u & 0x7FFFFFFFu) > 0x7F800000u) return static_cast<std::uint16_t>((u >> 16) | 0x0040u);
  u += 0x7FFFu + ((u >> 16) & 1u);
  return static_cast<std::uint16_t>(u >> 16);
}

// Rounding to float first and then to bf16 can be wrong when the first rounding lands exactly on a bf16
// halfway point; in that case the side of the exact value decides. Every bf16 halfway point is a float, so
// no other case can differ.
inline std::uint16_t double_to_bf16(double d) {
  const float f = static_cast<float>(d);
  const std::uint32_t u = std::bit_cast<std::uint32_t>(f);
  if (std::isfinite(f) && (u & 0xFFFFu) == 0x8000u && static_cast<double>(f) != d) {
    const bool away = std::fabs(d) > std::fabs(static_cast<double>(f));
    return static_cast<std::uint16_t>((u >> 16) + (away ? 1u : 0u));
  }
  return float_to_bf16(f);
}

// IEEE binary16, exactly (every half is a float): subnormals, signed zero, inf, NaN (payload kept).
inline float f16_to_float(std::uint16_t h) {
  const std::uint32_t sign = static_cast<std::uint32_t>(h & 0x8000u) << 16;
  const std::uint32_t exp = (h >> 10) & 0x1Fu;
  const std::uint32_t mant = h & 0x3FFu;
  if (exp == 0) {
    const float mag = std::ldexp(static_cast<float>(mant), -24);
    return sign ? -mag : mag;
  }
  if (exp == 31) return std::bit_cast<float>(sign | 0x7F800000u | (mant << 13));
  return std::bit_cast<float>(sign | ((exp + 112u) << 23) | (mant << 13));
}

// ---- the tensor table ----------------------------------------------------------------------------------

// One stored tensor: its dtype, logical shape (row-major) and raw little-endian bytes.
struct TensorBytes {
  DType dtype = DType::F32;
  std::vector<Index> shape;
  std::vector<std::uint8_t> data;

  Index numel() const { return detail::shape_numel(shape); }

  // Encodes the numel(shape) values (row-major) as dtype: F32, F64 or BF16 (F16 is read-only).
  template <class T>
  static TensorBytes encode(const T* values, std::vector<Index> shape, DType dtype) {
    static_assert(std::is_same_v<T, float> || std::is_same_v<T, double>, "TensorBytes: T must be float or double");
    if (dtype == DType::F16) throw ShapeError("TensorBytes::encode: writing F16 is not supported (use F32 or BF16)");
    for (Index d : shape)
      if (d < 0) throw ShapeError("TensorBytes::encode: negative dimension in shape " + detail::dims_string(shape));
    TensorBytes t;
    t.dtype = dtype;
    t.shape = std::move(shape);
    const size_t n = static_cast<size_t>(t.numel());
    t.data.resize(n * dtype_size(dtype));
    std::uint8_t* out = t.data.data();
    for (size_t i = 0; i < n; ++i) {
      switch (dtype) {
        case DType::F32: {
          const float v = static_cast<float>(values[i]);
          std::memcpy(out + 4 * i, &v, 4);
          break;
        }
        case DType::F64: {
          const double v = static_cast<double>(values[i]);
          std::memcpy(out + 8 * i, &v, 8);
          break;
        }
        case DType::BF16: {
          const std::uint16_t v = std::is_same_v<T, double> ? double_to_bf16(static_cast<double>(values[i]))
                                                           : float_to_bf16(static_cast<float>(values[i]));
          std::memcpy(out + 2 * i, &v, 2);
          break;
        }
        case DType::F16: break;  // refused above
      }
    }
    return t;
  }

  // A matrix (any Eigen expression of float or double) stored as [rows, cols], or under the given logical
  // shape ({} is a scalar); the values are taken in row-major order.
  template <class Derived>
  static TensorBytes from_matrix(const Eigen::MatrixBase<Derived>& m, DType dtype) {
    return from_matrix(m, dtype, {m.rows(), m.cols()});
  }
  template <class Derived>
  static TensorBytes from_matrix(const Eigen::MatrixBase<Derived>& m, DType dtype, std::vector<Index> shape) {
    using T = typename Derived::Scalar;
    if (detail::shape_numel(shape) != m.size())
      throw ShapeError("TensorBytes::from_matrix: shape " + detail::dims_string(shape) + " does not hold a " +
                       shape_of(m) + " matrix");
    const Matrix<T> rm = m;
    return encode(rm.data(), std::move(shape), dtype);
  }

  // Every element, decoded, in row-major order.
  template <class T>
  std::vector<T> values() const {
    static_assert(std::is_same_v<T, float> || std::is_same_v<T, double>, "TensorBytes: T must be float or double");
    const size_t n = static_cast<size_t>(numel());
    if (data.size() != n * dtype_size(dtype))
      throw ShapeError("TensorBytes::values: " + std::to_string(data.size()) + " bytes for shape " +
                       detail::dims_string(shape) + " of " + dtype_name(dtype));
    std::vector<T> out(n);
    const std::uint8_t* in = data.data();
    for (size_t i = 0; i < n; ++i) {
      switch (dtype) {
        case DType::F32: {
          float v;
          std::memcpy(&v, in + 4 * i, 4);
          out[i] = static_cast<T>(v);
          break;
        }
        case DType::F64: {
          double v;
          std::memcpy(&v, in + 8 * i, 8);
          out[i] = static_cast<T>(v);
          break;
        }
        case DType::BF16:
        case DType::F16: {
          std::uint16_t v;
          std::memcpy(&v, in + 2 * i, 2);
          out[i] = static_cast<T>(dtype == DType::BF16 ? bf16_to_float(v) : f16_to_float(v));
          break;
        }
      }
    }
    return out;
  }

  // The values as a rows x cols row-major matrix; rows * cols must equal numel().
  template <class T>
  Matrix<T> matrix(Index rows, Index cols) const {
    if (rows * cols != numel())
      throw ShapeError("TensorBytes::matrix: a " + shape_string(rows, cols) + " matrix cannot hold shape " +
                       detail::dims_string(shape));
    const std::vector<T> v = values<T>();
    Matrix<T> m(rows, cols);
    if (!v.empty()) std::memcpy(m.data(), v.data(), v.size() * sizeof(T));
    return m;
  }
  // [d0*...*d(k-1), dk] (a 1-d [N] is [1, N], a scalar [1, 1]): how a batch of rows is laid out.
  template <class T>
  Matrix<T> matrix() const {
    if (shape.empty()) return matrix<T>(1, 1);
    Index rows = 1;
    for (size_t i = 0; i + 1 < shape.size(); ++i) rows *= shape[i];
    return matrix<T>(rows, shape.back());
  }
};

struct SafetensorsFile {
  std::map<std::string, TensorBytes> tensors;
  std::map<std::string, std::string> metadata;
};

// ---- reading -------------------------------------------------------------------------------------------

inline constexpr std::uint64_t kSafetensorsMaxHeader = 100'000'000;

// Parses the bytes of a safetensors file; `source` names it in error messages.
inline SafetensorsFile parse_safetensors(std::string_view bytes, const std::string& source) {
  using nlohmann::json;
  const std::string where = "safetensors file '" + source + "': ";
  auto error = [&](const std::string& what) { return FormatError(where + what); };
  auto tensor_error = [&](const std::string& name, const std::string& what) {
    return FormatError(where + "tensor '" + name + "': " + what);
  };

  if (bytes.size() < 8)
    throw error("file is " + std::to_string(bytes.size()) + " bytes, shorter than the 8-byte header length");
  std::uint64_t n = 0;
  for (int i = 7; i >= 0; --i) n = (n << 8) | static_cast<unsigned char>(bytes[static_cast<size_t>(i)]);
  if (n > kSafetensorsMaxHeader)
    throw error("header length " + std::to_string(n) + " exceeds the limit of " +
                std::to_string(kSafetensorsMaxHeader) + " bytes");
  if (n > bytes.size() - 8)
    throw error("header length " + std::to_string(n) + " but only " + std::to_string(bytes.size() - 8) +
                " bytes follow the 8-byte length");
  const std::string_view header = bytes.substr(8, static_cast<size_t>(n));
  const std::string_view buffer = bytes.substr(8 + static_cast<size_t>(n));

  // Duplicate keys at any depth, found while parsing (the DOM keeps only the last one).
  std::vector<std::set<std::string>> open_objects;
  std::string duplicate;
  bool duplicate_top = false;
  json::parser_callback_t track = [&](int, json::parse_event_t ev, json& parsed) {
    if (ev == json::parse_event_t::object_start) {
      open_objects.emplace_back();
    } else if (ev == json::parse_event_t::object_end) {
      if (!open_objects.empty()) open_objects.pop_back();
    } else if (ev == json::parse_event_t::key && !open_objects.empty() && duplicate.empty()) {
      const std::string& k = parsed.get_ref<const std::string&>();
      if (!open_objects.back().insert(k).second) {
        duplicate = k;
        duplicate_top = open_objects.size() == 1;
      }
    }
    return true;
  };
  json j;
  try {
    j = json::parse(header.begin(), header.end(), track);
  } catch (const json::exception& e) {
    throw error("header is not valid JSON: " + std::string(e.what()));
  }
  if (!j.is_object()) throw error("header must be a JSON object, got " + std::string(j.type_name()));
  if (!duplicate.empty())
    throw error(duplicate_top ? "tensor name '" + duplicate + "' appears twice in the header"
                              : "key '" + duplicate + "' appears twice inside one header entry");

  SafetensorsFile out;
  struct Span {
    std::uint64_t begin, end;
    std::string name;
  };
  std::vector<Span> spans;

  auto non_negative_integer = [](const json& v, std::uint64_t& x) {
    if (v.is_number_unsigned()) {
      x = v.get<std::uint64_t>();
      return true;
    }
    if (v.is_number_integer() && v.get<std::int64_t>() >= 0) {
      x = static_cast<std::uint64_t>(v.get<std::int64_t>());
      return true;
    }
    return false;
  };

  for (auto it = j.begin(); it != j.end(); ++it) {
    const std::string& name = it.key();
    const json& e = it.value();
    if (name == "__metadata__") {
      if (!e.is_object()) throw error("\"__metadata__\" must be an object of strings, got " + std::string(e.type_name()));
      for (auto m = e.begin(); m != e.end(); ++m) {
        if (!m.value().is_string())
          throw error("\"__metadata__\" value of '" + m.key() + "' must be a string, got " +
                      std::string(m.value().type_name()));
        out.metadata[m.key()] = m.value().get<std::string>();
      }
      continue;
    }
    if (!e.is_object())
      throw tensor_error(name, "entry must be an object {dtype, shape, data_offsets}, got " + std::string(e.type_name()));
    for (auto f = e.begin(); f != e.end(); ++f)
      if (f.key() != "dtype" && f.key() != "shape" && f.key() != "data_offsets")
        throw tensor_error(name, "unexpected field '" + f.key() + "' (expected only dtype, shape, data_offsets)");
    for (const char* field : {"dtype", "shape", "data_offsets"})
      if (!e.contains(field)) throw tensor_error(name, "missing field '" + std::string(field) + "'");

    const json& jd = e["dtype"];
    if (!jd.is_string()) throw tensor_error(name, "field 'dtype' must be a string, got " + std::string(jd.type_name()));
    const auto dtype = parse_dtype(jd.get<std::string>());
    if (!dtype)
      throw tensor_error(name, "dtype '" + jd.get<std::string>() + "' is not supported (expected F16, BF16, F32 or F64)");

    const json& js = e["shape"];
    if (!js.is_array()) throw tensor_error(name, "field 'shape' must be an array, got " + std::string(js.type_name()));
    TensorBytes t;
    t.dtype = *dtype;
    std::uint64_t numel = 1;
    for (size_t i = 0; i < js.size(); ++i) {
      std::uint64_t d = 0;
      if (!non_negative_integer(js[i], d))
        throw tensor_error(name, "shape[" + std::to_string(i) + "] is " + js[i].dump() +
                                     ", dims must be non-negative integers");
      if (d > static_cast<std::uint64_t>(INT64_MAX) || __builtin_mul_overflow(numel, d, &numel) ||
          numel > static_cast<std::uint64_t>(INT64_MAX) / 8)
        throw tensor_error(name, "shape " + js.dump() + " has an element count that overflows");
      t.shape.push_back(static_cast<Index>(d));
    }

    const json& jo = e["data_offsets"];
    if (!jo.is_array() || jo.size() != 2)
      throw tensor_error(name, "field 'data_offsets' must be an array [begin, end], got " + jo.dump());
    std::uint64_t begin = 0, end = 0;
    if (!non_negative_integer(jo[0], begin) || !non_negative_integer(jo[1], end))
      throw tensor_error(name, "data_offsets " + jo.dump() + " must be non-negative integers");
    if (begin > end) throw tensor_error(name, "data_offsets " + jo.dump() + ": begin is after end");
    if (end > buffer.size())
      throw tensor_error(name, "data_offsets " + jo.dump() + " end beyond the data buffer of " +
                                   std::to_string(buffer.size()) + " bytes");
    const std::uint64_t want = numel * dtype_size(*dtype);
    if (want != end - begin)
      throw tensor_error(name, "shape " + detail::dims_string(t.shape) + " of " + dtype_name(*dtype) + " needs " +
                                   std::to_string(want) + " bytes but data_offsets " + jo.dump() + " span " +
                                   std::to_string(end - begin));
    t.data.assign(buffer.begin() + static_cast<std::ptrdiff_t>(begin), buffer.begin() + static_cast<std::ptrdiff_t>(end));
    spans.push_back({begin, end, name});
    out.tensors.emplace(name, std::move(t));
  }

  std::sort(spans.begin(), spans.end(), [](const Span& a, const Span& b) {
    return a.begin != b.begin ? a.begin < b.begin : a.end < b.end;
  });
  std::uint64_t pos = 0;
  const Span* prev = nullptr;
  for (const Span& s : spans) {
    const std::string range = "[" + std::to_string(s.begin) + ", " + std::to_string(s.end) + "]";
    if (s.begin < pos)
      throw tensor_error(s.name, "data_offsets " + range + " overlap tensor '" + prev->name + "' [" +
                                     std::to_string(prev->begin) + ", " + std::to_string(prev->end) + "]");
    if (s.begin > pos)
      throw tensor_error(s.name, "data_offsets " + range + " leave a gap of " + std::to_string(s.begin - pos) +
                                     " bytes after " + (prev ? "tensor '" + prev->name + "'" : "the buffer start") +
                                     " (tensors must tile the data buffer)");
    pos = s.end;
    prev = &s;
  }
  if (pos != buffer.size())
    throw error("the data buffer has " + std::to_string(buffer.size() - pos) + " bytes after the last tensor (of " +
                std::to_string(buffer.size()) + "); tensors must tile the data buffer");
  return out;
}

inline SafetensorsFile read_safetensors(const std::filesystem::path& path) {
  return parse_safetensors(read_file_bytes(path), path.string());
}

// ---- writing -------------------------------------------------------------------------------------------

namespace detail {
// The header bytes (padded to a multiple of 8) for tensors laid out in name order.
inline std::string safetensors_header(const SafetensorsFile& file, const std::string& dest) {
  using nlohmann::json;
  std::string h = "{";
  auto key = [&](const std::string& k) {
    try {
      return json(k).dump();
    } catch (const json::exception&) {
      throw ShapeError("write_safetensors '" + dest + "': string '" + k + "' is not valid UTF-8");
    }
  };
  if (!file.metadata.empty()) {
    h += "\"__metadata__\":{";
    bool first = true;
    for (const auto& [k, v] : file.metadata) {
      h += (first ? "" : ",") + key(k) + ":" + key(v);
      first = false;
    }
    h += "}";
  }
  std::uint64_t offset = 0;
  bool first = file.metadata.empty();
  for (const auto& [name, t] : file.tensors) {
    if (name.empty() || name == "__metadata__")
      throw ShapeError("write_safetensors '" + dest + "': '" + name + "' is not a valid tensor name");
    for (Index d : t.shape)
      if (d < 0)
        throw ShapeError("write_safetensors '" + dest + "': tensor '" + name + "' has negative shape " +
                         dims_string(t.shape));
    const std::uint64_t size = static_cast<std::uint64_t>(t.numel()) * dtype_size(t.dtype);
    if (t.data.size() != size)
      throw ShapeError("write_safetensors '" + dest + "': tensor '" + name + "' of shape " + dims_string(t.shape) +
                       " and dtype " + dtype_name(t.dtype) + " needs " + std::to_string(size) + " bytes, has " +
                       std::to_string(t.data.size()));
    json shape = json::array();
    for (Index d : t.shape) shape.push_back(d);
    // Appended piece by piece: a chain of operator+ on temporaries trips GCC 12's -Wrestrict false positive.
    if (!first) h += ',';
    h += key(name);
    h += ":{\"dtype\":\"";
    h += dtype_name(t.dtype);
    h += "\",\"shape\":";
    h += shape.dump();
    h += ",\"data_offsets\":[";
    h += std::to_string(offset);
    h += ',';
    h += std::to_string(offset + size);
    h += "]}";
    offset += size;
    first = false;
  }
  h += "}";
  h.append((8 - h.size() % 8) % 8, ' ');
  return h;
}
}  // namespace detail

// Writes atomically: on any exception the destination keeps its previous contents (or stays absent).
inline void write_safetensors(const std::filesystem::path& path, const SafetensorsFile& file) {
  const std::string header = detail::safetensors_header(file, path.string());
  unsigned char len[8];
  std::uint64_t n = header.size();
  for (int i = 0; i < 8; ++i, n >>= 8) len[i] = static_cast<unsigned char>(n & 0xFF);
  AtomicFile f(path);
  f.write(len, 8);
  f.write(header);
  for (const auto& [name, t] : file.tensors) f.write(t.data.data(), t.data.size());
  f.commit();
}

}  // namespace fcm
