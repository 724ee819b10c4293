// NumPy .npy files: read and write, with the header validated here before xtensor sees the data.
//
// xtensor 0.24.3's loader reports malformed files badly or not at all (it reads past a truncated file,
// rejects version 3.0, and mis-decodes a header length whose byte is >= 0x80 because it sign-extends
// `char`, so a valid file with a 182-byte header fails). So every file is checked here first — magic, version
// 1.0/2.0/3.0, header length within the file, the dict {descr, fortran_order, shape} and nothing else, a
// supported descr, shape product x itemsize == the bytes that remain — and each failure is a FormatError
// naming the file and the field. The validated array is then handed to xt::load_npy under a canonical
// header. Writing goes through xt::dump_npy and AtomicFile.
//
// Supported descr: '<f4', '<f8', '<i4', '<i8' (little-endian only). Fortran-order files are rejected
// (np.save(np.ascontiguousarray(a)) writes C order): every fcm tensor is row-major.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/io/atomic_file.hpp"

#define FCM_DETAIL_XTENSOR_ALLOWED
#include "fcm/detail/xtensor.hpp"
#undef FCM_DETAIL_XTENSOR_ALLOWED

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <limits>
#include <sstream>
#include <string>
#include <string_view>
#include <type_traits>
#include <vector>

namespace fcm::inline FCM_ABI {

// A validated .npy header.
struct NpyHeader {
  int version = 1;                 // major version: 1, 2 or 3
  std::string descr;               // '<f4', '<f8', '<i4' or '<i8'
  bool fortran_order = false;      // always false once validated
  std::vector<Index> shape;
  size_t data_offset = 0;          // bytes before the data
  size_t itemsize() const { return descr.size() == 3 && descr[2] == '8' ? 8 : 4; }
  bool is_float() const { return descr.size() == 3 && descr[1] == 'f'; }
  Index numel() const { return detail::shape_numel(shape); }
};

// An N-d array: shape and row-major values.
template <class T>
struct NpyArray {
  std::vector<Index> shape;
  std::vector<T> data;
  Index numel() const { return detail::shape_numel(shape); }
};

// A matrix [d0*...*d(k-1), dk] (a 1-d [N] is [1, N], a scalar [1, 1]) and the file's N-d shape.
template <class T>
struct NpyMatrix {
  Matrix<T> matrix;
  std::vector<Index> shape;
};

struct NpyLoadOptions {
  bool allow_nonfinite = false;  // NaN and +-inf raise FormatError naming the first bad index unless set
};

namespace detail {

// The header dict, a Python literal: {'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }
class NpyDictParser {
 public:
  NpyDictParser(std::string_view text, std::string where) : s_(text), where_(std::move(where)) {}

  NpyHeader parse() {
    NpyHeader h;
    bool have_descr = false, have_order = false, have_shape = false;
    ws();
    expect('{', "the header dict to start with '{'");
    for (;;) {
      ws();
      if (peek() == '}') break;
      const std::string key = string_literal("a quoted key");
      ws();
      expect(':', "':' after key '" + key + "'");
      ws();
      if (key == "descr") {
        dup(have_descr, key);
        h.descr = string_literal("a quoted string for 'descr'");
      } else if (key == "fortran_order") {
        dup(have_order, key);
        if (take("True")) h.fortran_order = true;
        else if (take("False")) h.fortran_order = false;
        else fail("field 'fortran_order' must be True or False");
      } else if (key == "shape") {
        dup(have_shape, key);
        h.shape = tuple();
      } else {
        fail("unexpected field '" + key + "' (expected only descr, fortran_order, shape)");
      }
      ws();
      if (peek() == ',') {
        ++pos_;
        continue;
      }
      ws();
      if (peek() != '}') fail("expected ',' or '}' after field '" + key + "'");
    }
    ++pos_;
    for (; pos_ < s_.size(); ++pos_)
      if (!is_space(s_[pos_])) fail("unexpected text after the header dict");
    if (!have_descr) fail("field 'descr' is missing");
    if (!have_order) fail("field 'fortran_order' is missing");
    if (!have_shape) fail("field 'shape' is missing");
    return h;
  }

 private:
  static bool is_space(char c) { return c == ' ' || c == '\t' || c == '\n' || c == '\r'; }
  char peek() const { return pos_ < s_.size() ? s_[pos_] : '\0'; }
  void ws() {
    while (pos_ < s_.size() && is_space(s_[pos_])) ++pos_;
  }
  [[noreturn]] void fail(const std::string& what) const {
    throw FormatError(where_ + "header " + what + " (at offset " + std::to_string(pos_) + " of the header dict)");
  }
  void expect(char c, const std::string& what) {
    if (peek() != c) fail("expected " + what);
    ++pos_;
  }
  bool take(std::string_view word) {
    if (s_.substr(pos_, word.size()) != word) return false;
    pos_ += word.size();
    return true;
  }
  void dup(bool& seen, const std::string& key) {
    if (seen) fail("has field '" + key + "' twice");
    seen = true;
  }
  std::string string_literal(const std::string& what) {
    const char q = peek();
    if (q != '\'' && q != '"') fail("expected " + what);
    const size_t end = s_.find(q, pos_ + 1);
    if (end == std::string_view::npos) fail("has an unterminated string");
    std::string out(s_.substr(pos_ + 1, end - pos_ - 1));
    pos_ = end + 1;
    return out;
  }
  std::vector<Index> tuple() {
    expect('(', "field 'shape' to be a tuple of integers");
    std::vector<Index> dims;
    for (;;) {
      ws();
      if (peek() == ')') break;
      if (peek() < '0' || peek() > '9') fail("field 'shape' must hold non-negative integers");
      std::uint64_t d = 0;
      while (peek() >= '0' && peek() <= '9') {
        if (d > static_cast<std::uint64_t>(std::numeric_limits<Index>::max() / 10)) fail("field 'shape' has a dimension that overflows");
        d = d * 10 + static_cast<std::uint64_t>(peek() - '0');
        ++pos_;
      }
      if (peek() == 'L') ++pos_;  // Python 2 long literal, as old numpy wrote it
      dims.push_back(static_cast<Index>(d));
      ws();
      if (peek() == ',') {
        ++pos_;
        continue;
      }
      ws();
      if (peek() != ')') fail("field 'shape' must be a tuple of integers");
    }
    ++pos_;
    return dims;
  }

  std::string_view s_;
  std::string where_;
  size_t pos_ = 0;
};

inline std::string npy_where(const std::string& source) { return "npy file '" + source + "': "; }

// Loads the validated bytes through xtensor under a canonical header (version 1.0, header length bytes
// below 0x80 so xtensor's signed-char decoding reads them right).
template <class S>
std::vector<S> xtensor_load(std::string_view bytes, const NpyHeader& h) {
  std::string dict = "{'descr': '" + h.descr + "', 'fortran_order': False, 'shape': (";
  for (size_t i = 0; i < h.shape.size(); ++i) dict += std::to_string(h.shape[i]) + (h.shape.size() == 1 ? "," : i + 1 < h.shape.size() ? ", " : "");
  dict += "), }";
  size_t len = dict.size() + 1;
  while (len & 0x8080u) ++len;
  dict.append(len - dict.size() - 1, ' ');
  dict += '\n';
  std::string canon = "\x93NUMPY";
  canon += '\x01';
  canon += '\x00';
  canon += static_cast<char>(len & 0xFF);
  canon += static_cast<char>((len >> 8) & 0xFF);
  canon += dict;
  canon.append(bytes.substr(h.data_offset));
  std::istringstream in(std::move(canon));
  auto a = xt::load_npy<S>(in);
  return std::vector<S>(a.begin(), a.end());
}

template <class T>
constexpr const char* npy_descr() {
  if constexpr (std::is_same_v<T, float>) return "<f4";
  else if constexpr (std::is_same_v<T, double>) return "<f8";
  else if constexpr (std::is_same_v<T, std::int32_t>) return "<i4";
  else return "<i8";
}

template <class T>
constexpr bool npy_supported =
    std::is_same_v<T, float> || std::is_same_v<T, double> || std::is_same_v<T, std::int32_t> ||
    std::is_same_v<T, std::int64_t>;

template <class T, class S>
void convert_npy(const std::vector<S>& in, std::vector<T>& out, const std::string& where, const NpyHeader& h) {
  out.resize(in.size());
  for (size_t i = 0; i < in.size(); ++i) {
    if constexpr (std::is_integral_v<T> && std::is_integral_v<S> && sizeof(T) < sizeof(S)) {
      if (in[i] < std::numeric_limits<T>::min() || in[i] > std::numeric_limits<T>::max())
        throw FormatError(where + "value " + std::to_string(in[i]) + " at index " +
                          index_string(static_cast<Index>(i), h.shape) + " does not fit the requested 32-bit integers");
    }
    out[i] = static_cast<T>(in[i]);
  }
}

}  // namespace detail

// Validates the header of an in-memory .npy file (and that the data size matches it); `source` names the
// file in messages.
inline NpyHeader parse_npy_header(std::string_view bytes, const std::string& source) {
  const std::string where = detail::npy_where(source);
  static constexpr std::string_view magic("\x93NUMPY", 6);
  if (bytes.size() < 10)
    throw FormatError(where + "file is " + std::to_string(bytes.size()) + " bytes, too short for the 10-byte preamble");
  if (bytes.substr(0, 6) != magic) throw FormatError(where + "magic string '\\x93NUMPY' is missing");
  const int major = static_cast<unsigned char>(bytes[6]), minor = static_cast<unsigned char>(bytes[7]);
  if ((major < 1 || major > 3) || minor != 0)
    throw FormatError(where + "version " + std::to_string(major) + "." + std::to_string(minor) +
                      " is not supported (expected 1.0, 2.0 or 3.0)");
  const size_t len_bytes = major == 1 ? 2 : 4;
  if (bytes.size() < 8 + len_bytes)
    throw FormatError(where + "file is " + std::to_string(bytes.size()) + " bytes, too short for the header length");
  std::uint64_t header_len = 0;
  for (size_t i = len_bytes; i-- > 0;) header_len = (header_len << 8) | static_cast<unsigned char>(bytes[8 + i]);
  const size_t prefix = 8 + len_bytes;
  if (header_len > bytes.size() - prefix)
    throw FormatError(where + "header length " + std::to_string(header_len) + " but only " +
                      std::to_string(bytes.size() - prefix) + " bytes follow the preamble");
  NpyHeader h = detail::NpyDictParser(bytes.substr(prefix, header_len), where).parse();
  h.version = major;
  h.data_offset = prefix + header_len;
  if (h.descr != "<f4" && h.descr != "<f8" && h.descr != "<i4" && h.descr != "<i8")
    throw FormatError(where + "header field 'descr' is '" + h.descr +
                      "', which is not supported (expected '<f4', '<f8', '<i4' or '<i8')");
  if (h.fortran_order)
    throw FormatError(where + "header field 'fortran_order' is True; only C order is supported "
                      "(save np.ascontiguousarray(a))");
  std::uint64_t bytes_needed = h.itemsize();
  for (Index d : h.shape)
    if (__builtin_mul_overflow(bytes_needed, static_cast<std::uint64_t>(d), &bytes_needed))
      throw FormatError(where + "header field 'shape' " + detail::dims_string(h.shape) + " overflows");
  // An empty array's other dimensions still make strides: their product must fit an index too.
  Index stride_bytes = static_cast<Index>(h.itemsize());
  for (Index d : h.shape)
    if (d > 0 && __builtin_mul_overflow(stride_bytes, d, &stride_bytes))
      throw FormatError(where + "header field 'shape' " + detail::dims_string(h.shape) +
                        " overflows (the product of its non-zero dimensions is too large)");
  const size_t remaining = bytes.size() - h.data_offset;
  if (bytes_needed != remaining)
    throw FormatError(where + "header field 'shape' " + detail::dims_string(h.shape) + " of '" + h.descr + "' needs " +
                      std::to_string(bytes_needed) + " data bytes but the file has " + std::to_string(remaining));
  return h;
}

inline NpyHeader read_npy_header(const std::filesystem::path& path) {
  return parse_npy_header(read_file_bytes(path), path.string());
}

// The N-d array as T (float, double, int32_t or int64_t). Integers convert to floats; floats never convert
// to integers; int64 values that do not fit int32 are an error. parse_npy reads the bytes of a file (`source`
// names it in messages); load_npy reads the file.
template <class T>
NpyArray<T> parse_npy(std::string_view bytes, const std::string& source, const NpyLoadOptions& opt = {}) {
  static_assert(detail::npy_supported<T>, "fcm::parse_npy: T must be float, double, int32_t or int64_t");
  const std::string where = detail::npy_where(source);
  const NpyHeader h = parse_npy_header(bytes, source);
  if (std::is_integral_v<T> && h.is_float())
    throw FormatError(where + "header field 'descr' is '" + h.descr + "' but integers were requested");
  NpyArray<T> out;
  out.shape = h.shape;
  // An empty array has no values to read; xtensor's view of one with large other dimensions overflows its
  // stride arithmetic (found by fuzzing), so it is not asked.
  if (std::find(h.shape.begin(), h.shape.end(), Index(0)) != h.shape.end()) return out;
  if (h.descr == "<f4") detail::convert_npy(detail::xtensor_load<float>(bytes, h), out.data, where, h);
  else if (h.descr == "<f8") detail::convert_npy(detail::xtensor_load<double>(bytes, h), out.data, where, h);
  else if (h.descr == "<i4") detail::convert_npy(detail::xtensor_load<std::int32_t>(bytes, h), out.data, where, h);
  else detail::convert_npy(detail::xtensor_load<std::int64_t>(bytes, h), out.data, where, h);
  if constexpr (std::is_floating_point_v<T>) {
    if (!opt.allow_nonfinite) {
      const Index bad = detail::first_nonfinite(out.data.data(), static_cast<Index>(out.data.size()));
      if (bad >= 0)
        throw FormatError(where + "non-finite value (" + detail::nonfinite_name(static_cast<double>(out.data[static_cast<size_t>(bad)])) +
                          ") at index " + detail::index_string(bad, h.shape) + " of shape " + detail::dims_string(h.shape) +
                          (h.descr == "<f8" && std::is_same_v<T, float> ? " (after conversion to float)" : ""));
    }
  }
  return out;
}

template <class T>
NpyArray<T> load_npy(const std::filesystem::path& path, const NpyLoadOptions& opt = {}) {
  static_assert(detail::npy_supported<T>, "fcm::load_npy: T must be float, double, int32_t or int64_t");
  return parse_npy<T>(read_file_bytes(path), path.string(), opt);
}

template <class T>
NpyMatrix<T> load_npy_matrix(const std::filesystem::path& path, const NpyLoadOptions& opt = {}) {
  NpyArray<T> a = load_npy<T>(path, opt);
  Index rows = 1, cols = a.shape.empty() ? 1 : a.shape.back();
  for (size_t i = 0; i + 1 < a.shape.size(); ++i) rows *= a.shape[i];
  NpyMatrix<T> out;
  out.matrix.resize(rows, cols);
  if (!a.data.empty()) std::memcpy(out.matrix.data(), a.data.data(), a.data.size() * sizeof(T));
  out.shape = std::move(a.shape);
  return out;
}

// Writes values (row-major) under the given N-d shape, atomically.
template <class T>
void save_npy(const std::filesystem::path& path, const T* values, const std::vector<Index>& shape) {
  static_assert(detail::npy_supported<T>, "fcm::save_npy: T must be float, double, int32_t or int64_t");
  std::vector<std::size_t> xshape;
  for (Index d : shape) {
    if (d < 0) throw ShapeError("save_npy '" + path.string() + "': negative dimension in shape " + detail::dims_string(shape));
    xshape.push_back(static_cast<std::size_t>(d));
  }
  const std::size_t n = static_cast<std::size_t>(detail::shape_numel(shape));
  const std::string bytes = xt::dump_npy(xt::adapt(values, n, xt::no_ownership(), xshape));
  write_file_atomically(path, bytes);
}

template <class T>
void save_npy(const std::filesystem::path& path, const NpyArray<T>& a) {
  if (static_cast<size_t>(a.numel()) != a.data.size())
    throw ShapeError("save_npy '" + path.string() + "': shape " + detail::dims_string(a.shape) + " needs " +
                     std::to_string(a.numel()) + " values, got " + std::to_string(a.data.size()));
  save_npy(path, a.data.data(), a.shape);
}

// A matrix (any Eigen expression) as [rows, cols], or under an N-d shape whose product is rows * cols
// ({} is a scalar); the values are taken in row-major order.
template <class Derived>
void save_npy(const std::filesystem::path& path, const Eigen::MatrixBase<Derived>& m, const std::vector<Index>& shape) {
  if (detail::shape_numel(shape) != m.size())
    throw ShapeError("save_npy '" + path.string() + "': shape " + detail::dims_string(shape) + " does not hold a " +
                     shape_of(m) + " matrix");
  const Matrix<typename Derived::Scalar> rm = m;
  save_npy(path, rm.data(), shape);
}
template <class Derived>
void save_npy(const std::filesystem::path& path, const Eigen::MatrixBase<Derived>& m) {
  save_npy(path, m, std::vector<Index>{m.rows(), m.cols()});
}

}  // namespace fcm
