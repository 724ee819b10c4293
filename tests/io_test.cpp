// Serialisation: safetensors (read, write, strict validation), module checkpoints, .npy, atomic writes,
// checksummed directories and the staged multi-file commit.
#include <fcm/core.hpp>
#include <fcm/io/atomic_file.hpp>
#include <fcm/io/checkpoint.hpp>
#include <fcm/io/checksums.hpp>
#include <fcm/io/npy.hpp>
#include <fcm/io/safetensors.hpp>
#include <fcm/io/sha256.hpp>
#include <fcm/nn/linear.hpp>
#include <fcm/nn/mlp.hpp>

#include <catch2/catch.hpp>

#include "support/temp_dir.hpp"

#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <bit>
#include <cctype>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <numbers>
#include <string>
#include <vector>

namespace fs = std::filesystem;
using Catch::Matchers::Contains;
using fcm::DType;
using fcm::Index;
using fcm::Matrix;

namespace {

struct TempDir : fcm::test::TempDir {
  TempDir() : fcm::test::TempDir("fcm-io-test") {}
};


void write_bytes(const fs::path& p, const std::string& bytes) {
  std::ofstream f(p, std::ios::binary);
  f.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
}

std::string le64(std::uint64_t n) {
  std::string s(8, '\0');
  for (int i = 0; i < 8; ++i, n >>= 8) s[static_cast<size_t>(i)] = static_cast<char>(n & 0xFF);
  return s;
}

// A safetensors file from a literal header and data buffer.
std::string st_bytes(const std::string& header, const std::string& data) { return le64(header.size()) + header + data; }

std::string floats(std::initializer_list<float> v) {
  std::string s(v.size() * 4, '\0');
  std::memcpy(s.data(), v.begin(), s.size());
  return s;
}

// The message of the FormatError f throws; fails the test for no exception or another type.
template <class F>
std::string format_error(F&& f) {
  try {
    f();
  } catch (const fcm::FormatError& e) {
    return e.what();
  } catch (const std::exception& e) {
    FAIL("expected fcm::FormatError, got another exception: " << e.what());
  }
  FAIL("expected fcm::FormatError, nothing was thrown");
  return {};
}

std::string bad_safetensors(const TempDir& dir, const std::string& header, const std::string& data) {
  const fs::path p = dir / "bad.safetensors";
  write_bytes(p, st_bytes(header, data));
  return format_error([&] { fcm::read_safetensors(p); });
}

fs::path fixture(const std::string& name) { return fs::path(FCM_TEST_FIXTURES_DIR) / "io_ref" / name; }

template <class T = float>
Matrix<T> random_values(Index rows, Index cols, double scale = 1.0, std::uint64_t seed = 11) {
  fcm::Rng rng(seed);
  Matrix<T> m(rows, cols);
  for (Index i = 0; i < m.size(); ++i) m.data()[i] = static_cast<T>(scale * rng.normal());
  return m;
}

std::uint32_t bits(float f) { return std::bit_cast<std::uint32_t>(f); }

// Round to nearest even done the slow, obvious way in double: the two bf16 neighbours, the nearer one wins.
std::uint16_t bf16_reference(float x) {
  if (std::isnan(x)) return 0x7FC0;
  const std::uint32_t u = bits(x);
  const std::uint16_t lo = static_cast<std::uint16_t>(u >> 16);
  const std::uint16_t hi = static_cast<std::uint16_t>(lo + 1);  // next magnitude (may be inf)
  const double dx = std::fabs(static_cast<double>(x));
  const double dlo = std::fabs(static_cast<double>(fcm::bf16_to_float(lo)));
  const double dhi = std::fabs(static_cast<double>(fcm::bf16_to_float(hi)));
  if ((u & 0xFFFF) == 0) return lo;
  if (std::isinf(dhi)) {  // the halfway point to "2^128" decides overflow
    const double half = dlo + (std::ldexp(1.0, 128) - dlo) / 2;
    return dx < half || (dx == half && (lo & 1) == 0) ? lo : hi;
  }
  if (dx - dlo < dhi - dx) return lo;
  if (dx - dlo > dhi - dx) return hi;
  return (lo & 1) ? hi : lo;
}

}  // namespace

// ---- 16-bit codecs ---------------------------------------------------------------------------------------

TEST_CASE("float_to_bf16 rounds to nearest even at chosen values", "[io][bf16]") {
  CHECK(fcm::float_to_bf16(1.0f) == 0x3F80);
  CHECK(fcm::float_to_bf16(1.0f + 0x1p-8f) == 0x3F80);              // tie, even below
  CHECK(fcm::float_to_bf16(1.0f + 3 * 0x1p-8f) == 0x3F82);          // tie, odd below: up
  CHECK(fcm::float_to_bf16(1.0f + 0x1p-8f + 0x1p-20f) == 0x3F81);   // just above the tie
  CHECK(fcm::float_to_bf16(1.0f + 0x1p-8f - 0x1p-20f) == 0x3F80);   // just below
  CHECK(fcm::float_to_bf16(-(1.0f + 3 * 0x1p-8f)) == 0xBF82);
  CHECK(fcm::float_to_bf16(-0.0f) == 0x8000);
  CHECK(fcm::float_to_bf16(std::numeric_limits<float>::max()) == 0x7F80);  // overflows to inf
  CHECK(fcm::float_to_bf16(-std::numeric_limits<float>::infinity()) == 0xFF80);
  CHECK(fcm::float_to_bf16(0x1p-149f) == 0x0000);  // smallest float subnormal rounds to zero
  // NaN stays NaN, even one whose payload lives only in the dropped bits.
  for (std::uint32_t nan_bits : {0x7FC00000u, 0x7F800001u, 0xFF800001u, 0x7FFFFFFFu}) {
    const std::uint16_t b = fcm::float_to_bf16(std::bit_cast<float>(nan_bits));
    CHECK(std::isnan(fcm::bf16_to_float(b)));
    CHECK((b & 0x8000) == ((nan_bits >> 16) & 0x8000));
  }
  // From double in one rounding: 1 + 2^-8 + 2^-40 is above the tie, though as a float it sits on it.
  const double d = 1.0 + 0x1p-8 + 0x1p-40;
  CHECK(fcm::float_to_bf16(static_cast<float>(d)) == 0x3F80);
  CHECK(fcm::double_to_bf16(d) == 0x3F81);
  CHECK(fcm::double_to_bf16(1.0 + 0x1p-8 - 0x1p-40) == 0x3F80);
  CHECK(fcm::double_to_bf16(1.0 + 0x1p-8) == 0x3F80);
  CHECK(fcm::double_to_bf16(1e300) == 0x7F80);
  CHECK(std::isnan(fcm::bf16_to_float(fcm::double_to_bf16(std::nan("")))));
}

TEST_CASE("float_to_bf16 agrees with a slow reference on random bit patterns", "[io][bf16]") {
  fcm::Rng rng(7);
  int checked = 0;
  for (int i = 0; i < 200000; ++i) {
    const float x = std::bit_cast<float>(static_cast<std::uint32_t>(rng.next_u64()));
    const std::uint16_t got = fcm::float_to_bf16(x), want = bf16_reference(x);
    if (std::isnan(x)) {
      REQUIRE(std::isnan(fcm::bf16_to_float(got)));
      continue;
    }
    if (got != want) FAIL("x bits " << std::hex << bits(x) << ": got " << got << ", want " << want);
    ++checked;
  }
  CHECK(checked > 190000);
}

TEST_CASE("f16_to_float decodes known bit patterns exactly", "[io][f16]") {
  CHECK(fcm::f16_to_float(0x3C00) == 1.0f);
  CHECK(fcm::f16_to_float(0xC000) == -2.0f);
  CHECK(fcm::f16_to_float(0x7BFF) == 65504.0f);
  CHECK(fcm::f16_to_float(0x3555) == 0x1.554p-2f);
  CHECK(fcm::f16_to_float(0x0001) == 0x1p-24f);         // smallest subnormal
  CHECK(fcm::f16_to_float(0x03FF) == 1023 * 0x1p-24f);  // largest subnormal
  CHECK(fcm::f16_to_float(0x0400) == 0x1p-14f);         // smallest normal
  CHECK(fcm::f16_to_float(0x8001) == -0x1p-24f);
  CHECK(fcm::f16_to_float(0x0000) == 0.0f);
  CHECK(!std::signbit(fcm::f16_to_float(0x0000)));
  CHECK(std::signbit(fcm::f16_to_float(0x8000)));
  CHECK(fcm::f16_to_float(0x8000) == 0.0f);
  CHECK(fcm::f16_to_float(0x7C00) == std::numeric_limits<float>::infinity());
  CHECK(fcm::f16_to_float(0xFC00) == -std::numeric_limits<float>::infinity());
  CHECK(std::isnan(fcm::f16_to_float(0x7E00)));
  CHECK(std::isnan(fcm::f16_to_float(0x7C01)));  // signalling NaN with a one-bit payload
  CHECK(std::isnan(fcm::f16_to_float(0xFE00)));
}

// ---- safetensors round trips ----------------------------------------------------------------------------

TEST_CASE("safetensors F32 and F64 round trip bit-exactly, with metadata, scalars and empty tensors", "[io][safetensors]") {
  TempDir dir;
  Matrix<float> a = random_values(3, 4);
  a(0, 0) = -0.0f;
  a(0, 1) = std::numeric_limits<float>::max();
  a(0, 2) = std::numeric_limits<float>::denorm_min();
  a(0, 3) = -std::numeric_limits<float>::min();
  Matrix<double> b(2, 2);
  b << std::numbers::pi, -1e-310, 1e300, 0.1;
  fcm::SafetensorsFile f;
  f.tensors["b.weight"] = fcm::TensorBytes::from_matrix(a, DType::F32, {3, 2, 2});
  f.tensors["a.double"] = fcm::TensorBytes::from_matrix(b, DType::F64);
  f.tensors["scalar"] = fcm::TensorBytes::from_matrix(Matrix<float>::Constant(1, 1, 5.0f), DType::F32, {});
  f.tensors["empty"] = fcm::TensorBytes::from_matrix(Matrix<float>(0, 3), DType::F32);
  f.metadata = {{"step", "12"}, {"note", "unicode \xc3\xa9 and \"quotes\""}};
  const fs::path p = dir / "x.safetensors";
  fcm::write_safetensors(p, f);

  const fcm::SafetensorsFile g = fcm::read_safetensors(p);
  REQUIRE(g.tensors.size() == 4);
  CHECK(g.metadata == f.metadata);
  const auto& w = g.tensors.at("b.weight");
  CHECK(w.dtype == DType::F32);
  CHECK(w.shape == std::vector<Index>{3, 2, 2});
  const Matrix<float> a2 = w.matrix<float>(3, 4);
  for (Index i = 0; i < a.size(); ++i) CHECK(bits(a2.data()[i]) == bits(a.data()[i]));
  CHECK(w.matrix<float>().rows() == 6);  // default layout [d0*d1, d2]
  CHECK(w.matrix<float>().cols() == 2);
  const Matrix<double> b2 = g.tensors.at("a.double").matrix<double>();
  CHECK(b2.rows() == 2);
  CHECK(std::memcmp(b2.data(), b.data(), sizeof(double) * 4) == 0);
  CHECK(g.tensors.at("scalar").shape.empty());
  CHECK(g.tensors.at("scalar").matrix<double>()(0, 0) == 5.0);
  CHECK(g.tensors.at("empty").shape == std::vector<Index>{0, 3});
  CHECK(g.tensors.at("empty").matrix<float>().cols() == 3);

  // The layout the reference writer produces: metadata first, names sorted, data in that order, header
  // padded with spaces to 8 bytes.
  const std::string raw = fcm::read_file_bytes(p);
  std::uint64_t n = 0;
  std::memcpy(&n, raw.data(), 8);
  CHECK(n % 8 == 0);
  const std::string header = raw.substr(8, n);
  CHECK(header.rfind("{\"__metadata__\":", 0) == 0);
  CHECK(header.find("\"a.double\"") < header.find("\"b.weight\""));
  CHECK(header.find("\"b.weight\"") < header.find("\"empty\""));
  CHECK(header.find("\"a.double\":{\"dtype\":\"F64\",\"shape\":[2,2],\"data_offsets\":[0,32]}") != std::string::npos);
  CHECK(header.find_last_not_of(' ') == header.find_last_of('}'));
  CHECK(raw.size() == 8 + n + 32 + 48 + 0 + 4);
}

TEST_CASE("safetensors BF16 round trip is within bf16 precision and exactly the RNE bits", "[io][safetensors][bf16]") {
  TempDir dir;
  Matrix<float> a = random_values(5, 7, 100.0);
  a(0, 0) = 1.0f + 0x1p-8f;
  a(0, 1) = 1.0f + 3 * 0x1p-8f;
  a(0, 2) = std::numeric_limits<float>::quiet_NaN();
  fcm::SafetensorsFile f;
  f.tensors["x"] = fcm::TensorBytes::from_matrix(a, DType::BF16);
  CHECK(f.tensors["x"].data.size() == 2 * 35);
  fcm::write_safetensors(dir / "b.safetensors", f);
  const fcm::TensorBytes t = fcm::read_safetensors(dir / "b.safetensors").tensors.at("x");
  CHECK(t.dtype == DType::BF16);
  const Matrix<float> back = t.matrix<float>();
  for (Index i = 0; i < a.size(); ++i) {
    std::uint16_t stored;
    std::memcpy(&stored, t.data.data() + 2 * i, 2);
    CHECK(stored == fcm::float_to_bf16(a.data()[i]));
    if (i == 2) {
      CHECK(std::isnan(back.data()[i]));
      continue;
    }
    CHECK(std::fabs(back.data()[i] - a.data()[i]) <= std::fabs(a.data()[i]) * 0x1p-8f);
  }
  CHECK(back(0, 0) == 1.0f);
  CHECK(back(0, 1) == 1.0f + 4 * 0x1p-8f);
}

TEST_CASE("safetensors F16 tensors decode on read", "[io][safetensors][f16]") {
  TempDir dir;
  fcm::SafetensorsFile f;
  fcm::TensorBytes t;
  t.dtype = DType::F16;
  t.shape = {2, 2};
  const std::uint16_t h[4] = {0x3C00, 0x0001, 0xFC00, 0x7E00};
  t.data.resize(8);
  std::memcpy(t.data.data(), h, 8);
  f.tensors["h"] = t;
  fcm::write_safetensors(dir / "h.safetensors", f);
  const Matrix<double> m = fcm::read_safetensors(dir / "h.safetensors").tensors.at("h").matrix<double>();
  CHECK(m(0, 0) == 1.0);
  CHECK(m(0, 1) == 0x1p-24);
  CHECK(m(1, 0) == -std::numeric_limits<double>::infinity());
  CHECK(std::isnan(m(1, 1)));
  CHECK_THROWS_AS(fcm::TensorBytes::from_matrix(m, DType::F16), fcm::ShapeError);  // F16 is read-only
}

TEST_CASE("safetensors reads the reference file written by the Python writer (torch BF16, numpy F16)", "[io][safetensors][parity]") {
  const fcm::SafetensorsFile f = fcm::read_safetensors(fixture("ref.safetensors"));
  CHECK(f.metadata == std::map<std::string, std::string>{{"format", "pt"}, {"made_by", "gen_io.py"}});
  CHECK(f.tensors.size() == 9);
  const Matrix<float> a = f.tensors.at("f32").matrix<float>();
  Matrix<float> want(2, 3);
  want << 1.0f, -2.5f, 3.25f, 1e-3f, 65504.0f, -0.0f;
  CHECK(a == want);
  CHECK(std::signbit(a(1, 2)));

  // torch's bf16 of every source value equals ours, bit for bit, and so does the decoding.
  const auto& bf = f.tensors.at("bf16");
  REQUIRE(bf.dtype == DType::BF16);
  const std::vector<float> src = f.tensors.at("bf16_src").values<float>();
  const std::vector<float> bf_f32 = f.tensors.at("bf16_as_f32").values<float>();
  const std::vector<float> bf_dec = bf.values<float>();
  REQUIRE(src.size() == 16);
  for (size_t i = 0; i < src.size(); ++i) {
    std::uint16_t torch_bits;
    std::memcpy(&torch_bits, bf.data.data() + 2 * i, 2);
    INFO("value " << i << " = " << src[i]);
    if (std::isnan(src[i])) {  // torch's vectorised path writes NaN as 0xFFFF, ours as 0x7FC0: both NaN
      CHECK(std::isnan(fcm::bf16_to_float(fcm::float_to_bf16(src[i]))));
      CHECK(std::isnan(bf_dec[i]));
      continue;
    }
    CHECK(fcm::float_to_bf16(src[i]) == torch_bits);
    CHECK(bits(bf_dec[i]) == bits(bf_f32[i]));
  }

  // numpy's float16 -> float32 and ours agree exactly, subnormals, infinities, NaN and -0 included.
  const std::vector<float> h = f.tensors.at("f16").values<float>();
  const std::vector<float> h32 = f.tensors.at("f16_as_f32").values<float>();
  REQUIRE(h.size() == 12);
  for (size_t i = 0; i < h.size(); ++i) {
    INFO("f16 value " << i);
    if (std::isnan(h32[i])) CHECK(std::isnan(h[i]));
    else CHECK(bits(h[i]) == bits(h32[i]));
  }
  CHECK(h[3] == 0x1p-24f);

  const std::vector<double> d = f.tensors.at("f64").values<double>();
  CHECK(d == std::vector<double>{std::numbers::pi, -1e-300, 1e300});
  CHECK(f.tensors.at("scalar").shape.empty());
  CHECK(f.tensors.at("scalar").values<float>() == std::vector<float>{7.0f});
  CHECK(f.tensors.at("empty").shape == std::vector<Index>{0, 3});
}

// ---- safetensors validation -----------------------------------------------------------------------------

TEST_CASE("safetensors rejects malformed files, naming the file and the tensor", "[io][safetensors][errors]") {
  TempDir dir;
  const std::string path = (dir / "bad.safetensors").string();
  const std::string data24 = floats({1, 2, 3, 4, 5, 6});
  auto entry = [](const std::string& name, const std::string& dtype, const std::string& shape, const std::string& off) {
    return "\"" + name + "\":{\"dtype\":" + dtype + ",\"shape\":" + shape + ",\"data_offsets\":" + off + "}";
  };

  SECTION("a file shorter than the length field") {
    write_bytes(path, "abcde");
    const std::string m = format_error([&] { fcm::read_safetensors(path); });
    CHECK_THAT(m, Contains(path) && Contains("5 bytes") && Contains("8-byte header length"));
  }
  SECTION("a header length beyond the file") {
    write_bytes(path, le64(1000) + "{}");
    CHECK_THAT(format_error([&] { fcm::read_safetensors(path); }),
               Contains(path) && Contains("header length 1000") && Contains("only 2 bytes follow"));
  }
  SECTION("an absurd header length") {
    write_bytes(path, le64(std::uint64_t(1) << 40) + "{}");
    CHECK_THAT(format_error([&] { fcm::read_safetensors(path); }), Contains(path) && Contains("exceeds the limit"));
  }
  SECTION("a real file cut short") {
    fcm::SafetensorsFile f;
    f.tensors["w"] = fcm::TensorBytes::from_matrix(Matrix<float>::Ones(2, 3), DType::F32);
    fcm::write_safetensors(path, f);
    std::string raw = fcm::read_file_bytes(path);
    write_bytes(path, raw.substr(0, raw.size() - 5));
    CHECK_THAT(format_error([&] { fcm::read_safetensors(path); }),
               Contains(path) && Contains("tensor 'w'") && Contains("beyond the data buffer"));
    write_bytes(path, raw.substr(0, 20));
    CHECK_THAT(format_error([&] { fcm::read_safetensors(path); }), Contains(path) && Contains("header length"));
  }
  SECTION("invalid JSON") {
    CHECK_THAT(bad_safetensors(dir, "{\"w\":{\"dtype\":", data24), Contains(path) && Contains("not valid JSON"));
  }
  SECTION("a header that is not an object") {
    CHECK_THAT(bad_safetensors(dir, "[1,2]", ""), Contains(path) && Contains("must be a JSON object") && Contains("array"));
  }
  SECTION("a wrong dtype string") {
    CHECK_THAT(bad_safetensors(dir, "{" + entry("w", "\"F33\"", "[2,3]", "[0,24]") + "}", data24),
               Contains(path) && Contains("tensor 'w'") && Contains("dtype 'F33'"));
    CHECK_THAT(bad_safetensors(dir, "{" + entry("w", "\"I32\"", "[2,3]", "[0,24]") + "}", data24),
               Contains("tensor 'w'") && Contains("dtype 'I32' is not supported"));
  }
  SECTION("a dtype of the wrong JSON type") {
    CHECK_THAT(bad_safetensors(dir, "{" + entry("w", "32", "[2,3]", "[0,24]") + "}", data24),
               Contains(path) && Contains("tensor 'w'") && Contains("field 'dtype' must be a string"));
  }
  SECTION("a missing or unexpected field") {
    CHECK_THAT(bad_safetensors(dir, "{\"w\":{\"dtype\":\"F32\",\"data_offsets\":[0,24]}}", data24),
               Contains(path) && Contains("tensor 'w'") && Contains("missing field 'shape'"));
    CHECK_THAT(bad_safetensors(dir, "{\"w\":{\"dtype\":\"F32\",\"shape\":[6],\"data_offsets\":[0,24],\"x\":1}}", data24),
               Contains("tensor 'w'") && Contains("unexpected field 'x'"));
    CHECK_THAT(bad_safetensors(dir, "{\"w\":[1]}", data24), Contains("tensor 'w'") && Contains("entry must be an object"));
  }
  SECTION("negative, fractional or non-numeric dims") {
    CHECK_THAT(bad_safetensors(dir, "{" + entry("w", "\"F32\"", "[-2,3]", "[0,24]") + "}", data24),
               Contains(path) && Contains("tensor 'w'") && Contains("shape[0] is -2"));
    CHECK_THAT(bad_safetensors(dir, "{" + entry("w", "\"F32\"", "[2,1.5]", "[0,24]") + "}", data24),
               Contains("tensor 'w'") && Contains("shape[1] is 1.5"));
    CHECK_THAT(bad_safetensors(dir, "{" + entry("w", "\"F32\"", "\"2x3\"", "[0,24]") + "}", data24),
               Contains("tensor 'w'") && Contains("field 'shape' must be an array"));
  }
  SECTION("a shape that does not match the span") {
    CHECK_THAT(bad_safetensors(dir, "{" + entry("w", "\"F32\"", "[2,2]", "[0,24]") + "}", data24),
               Contains(path) && Contains("tensor 'w'") && Contains("needs 16 bytes") && Contains("span 24"));
  }
  SECTION("begin after end") {
    CHECK_THAT(bad_safetensors(dir, "{" + entry("w", "\"F32\"", "[0]", "[8,4]") + "}", data24),
               Contains(path) && Contains("tensor 'w'") && Contains("begin is after end"));
  }
  SECTION("offsets out of bounds") {
    CHECK_THAT(bad_safetensors(dir, "{" + entry("w", "\"F32\"", "[2,3]", "[4,28]") + "}", data24),
               Contains(path) && Contains("tensor 'w'") && Contains("[4,28]") && Contains("beyond the data buffer of 24"));
    CHECK_THAT(bad_safetensors(dir, "{" + entry("w", "\"F32\"", "[2,3]", "[0,-24]") + "}", data24),
               Contains("tensor 'w'") && Contains("non-negative integers"));
  }
  SECTION("overlapping tensors") {
    const std::string m = bad_safetensors(
        dir, "{" + entry("a", "\"F32\"", "[4]", "[0,16]") + "," + entry("b", "\"F32\"", "[2]", "[12,20]") + "}",
        floats({1, 2, 3, 4, 5, 6}));
    CHECK_THAT(m, Contains(path) && Contains("tensor 'b'") && Contains("overlap tensor 'a'"));
  }
  SECTION("gaps and trailing bytes (the tensors must tile the buffer, as in the reference validator)") {
    CHECK_THAT(bad_safetensors(dir, "{" + entry("a", "\"F32\"", "[2]", "[0,8]") + "," + entry("b", "\"F32\"", "[2]", "[12,20]") + "}",
                               floats({1, 2, 3, 4, 5})),
               Contains(path) && Contains("tensor 'b'") && Contains("gap of 4 bytes after tensor 'a'"));
    CHECK_THAT(bad_safetensors(dir, "{" + entry("a", "\"F32\"", "[4]", "[0,16]") + "}", data24),
               Contains(path) && Contains("8 bytes after the last tensor"));
  }
  SECTION("duplicate tensor names") {
    CHECK_THAT(bad_safetensors(dir, "{" + entry("w", "\"F32\"", "[6]", "[0,24]") + "," + entry("w", "\"F32\"", "[6]", "[0,24]") + "}", data24),
               Contains(path) && Contains("tensor name 'w' appears twice"));
    CHECK_THAT(bad_safetensors(dir, "{\"w\":{\"dtype\":\"F32\",\"dtype\":\"F32\",\"shape\":[6],\"data_offsets\":[0,24]}}", data24),
               Contains("key 'dtype' appears twice"));
  }
  SECTION("metadata values that are not strings") {
    CHECK_THAT(bad_safetensors(dir, "{\"__metadata__\":{\"step\":12}}", ""),
               Contains(path) && Contains("__metadata__") && Contains("'step' must be a string"));
    CHECK_THAT(bad_safetensors(dir, "{\"__metadata__\":[1]}", ""), Contains("__metadata__") && Contains("object"));
  }
  SECTION("a missing file is an IoError naming it") {
    try {
      fcm::read_safetensors(dir / "absent.safetensors");
      FAIL("no exception");
    } catch (const fcm::IoError& e) {
      CHECK_THAT(std::string(e.what()), Contains("absent.safetensors") && Contains("No such file"));
    }
  }
}

TEST_CASE("safetensors accepts what it should: whitespace padding, zero-size tensors, no tensors", "[io][safetensors]") {
  TempDir dir;
  const fs::path p = dir / "ok.safetensors";
  write_bytes(p, st_bytes("{\"e\":{\"dtype\":\"F32\",\"shape\":[0],\"data_offsets\":[0,0]},"
                          "\"w\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[0,4]}}    ",
                          floats({2})));
  const auto f = fcm::read_safetensors(p);
  CHECK(f.tensors.at("w").values<float>() == std::vector<float>{2});
  CHECK(f.tensors.at("e").numel() == 0);
  fcm::write_safetensors(p, fcm::SafetensorsFile{});
  CHECK(fcm::read_file_bytes(p) == le64(8) + "{}      ");
  CHECK(fcm::read_safetensors(p).tensors.empty());
}

TEST_CASE("write_safetensors refuses inconsistent tensors and leaves nothing behind", "[io][safetensors][errors]") {
  TempDir dir;
  fcm::SafetensorsFile f;
  fcm::TensorBytes t = fcm::TensorBytes::from_matrix(Matrix<float>::Ones(2, 2), DType::F32);
  t.data.pop_back();
  f.tensors["w"] = t;
  CHECK_THROWS_WITH(fcm::write_safetensors(dir / "x.safetensors", f), Contains("tensor 'w'") && Contains("needs 16 bytes"));
  f.tensors.clear();
  f.tensors["__metadata__"] = fcm::TensorBytes::from_matrix(Matrix<float>::Ones(1, 1), DType::F32);
  CHECK_THROWS_AS(fcm::write_safetensors(dir / "x.safetensors", f), fcm::ShapeError);
  CHECK(dir.entry_names().empty());
}

// ---- module checkpoints ---------------------------------------------------------------------------------

namespace {
fcm::MlpConfig tiny_mlp() { return fcm::MlpConfig{3, 5, 2}; }

template <class T>
fcm::Mlp<T> random_mlp(std::uint64_t seed) {
  fcm::Mlp<T> m(tiny_mlp());
  fcm::initialize<T>(m, seed);
  fcm::Rng rng(seed + 1);
  for (auto& [n, p] : fcm::named_parameters<T>(m))
    for (Index i = 0; i < p->value.size(); ++i) p->value.data()[i] = static_cast<T>(rng.normal());  // biases too
  return m;
}

// The Mlp's parameters as a safetensors table, with one tensor changed by `edit`.
template <class Edit>
void write_edited(const fs::path& p, Edit edit) {
  auto m = random_mlp<float>(3);
  fcm::SafetensorsFile f;
  for (auto& [n, prm] : fcm::named_parameters<float>(m))
    f.tensors[n] = fcm::TensorBytes::encode(prm->value.data(), prm->shape, DType::F32);
  edit(f);
  fcm::write_safetensors(p, f);
}
}  // namespace

TEST_CASE("a module saved and loaded into a fresh module has identical values", "[io][checkpoint]") {
  TempDir dir;
  auto src = random_mlp<float>(1);
  const fs::path p = dir / "mlp.safetensors";
  fcm::save_module<float>(p, src, {DType::F32, {{"epoch", "3"}}});

  // The file reads like a PyTorch state_dict: hierarchical names, logical shapes, biases 1-d.
  const auto f = fcm::read_safetensors(p);
  REQUIRE(f.tensors.size() == 4);
  CHECK(f.tensors.at("fc1.weight").shape == std::vector<Index>{5, 3});
  CHECK(f.tensors.at("fc1.bias").shape == std::vector<Index>{5});
  CHECK(f.tensors.at("fc2.weight").shape == std::vector<Index>{2, 5});
  CHECK(f.tensors.at("fc2.bias").shape == std::vector<Index>{2});

  auto dst = random_mlp<float>(99);
  const auto meta = fcm::load_module<float>(p, dst);
  CHECK(meta.at("epoch") == "3");
  auto a = fcm::named_parameters<float>(src), b = fcm::named_parameters<float>(dst);
  for (size_t i = 0; i < a.size(); ++i) {
    INFO(a[i].first);
    CHECK(a[i].second->value == b[i].second->value);
  }
  const Matrix<float> x = random_values(4, 3);
  CHECK(src.forward(x) == dst.forward(x));

  SECTION("double modules round trip exactly through F64, and into float within float rounding") {
    auto d = random_mlp<double>(5);
    fcm::save_module<double>(p, d, {DType::F64, {}});
    auto d2 = random_mlp<double>(6);
    fcm::load_module<double>(p, d2);
    CHECK(d.fc1().weight().value == d2.fc1().weight().value);
    CHECK(d.fc2().bias().value == d2.fc2().bias().value);
    auto fl = random_mlp<float>(6);
    fcm::load_module<float>(p, fl);
    CHECK(fl.fc1().weight().value == d.fc1().weight().value.cast<float>());
  }
  SECTION("BF16 checkpoints hold the bf16-rounded values") {
    fcm::save_module<float>(p, src, {DType::BF16, {}});
    CHECK(fcm::read_safetensors(p).tensors.at("fc1.weight").dtype == DType::BF16);
    fcm::load_module<float>(p, dst);
    const Matrix<float>& w = src.fc1().weight().value;
    for (Index i = 0; i < w.size(); ++i)
      CHECK(dst.fc1().weight().value.data()[i] == fcm::bf16_to_float(fcm::float_to_bf16(w.data()[i])));
  }
}

TEST_CASE("load_module is strict: missing, unexpected, mis-shaped and non-finite tensors", "[io][checkpoint][errors]") {
  TempDir dir;
  const fs::path p = dir / "ck.safetensors";
  const std::string ps = p.string();
  auto m = random_mlp<float>(8);
  const Matrix<float> before = m.fc1().weight().value;
  auto unchanged = [&] { CHECK(m.fc1().weight().value == before); };

  SECTION("a missing tensor") {
    write_edited(p, [](fcm::SafetensorsFile& f) { f.tensors.erase("fc2.bias"); });
    CHECK_THAT(format_error([&] { fcm::load_module<float>(p, m); }),
               Contains(ps) && Contains("tensor 'fc2.bias' is missing"));
    unchanged();
  }
  SECTION("an unexpected tensor, and the option that allows it") {
    write_edited(p, [](fcm::SafetensorsFile& f) {
      f.tensors["fc3.weight"] = fcm::TensorBytes::from_matrix(Matrix<float>::Ones(1, 1), DType::F32);
    });
    CHECK_THAT(format_error([&] { fcm::load_module<float>(p, m); }),
               Contains(ps) && Contains("tensor 'fc3.weight' is not a parameter"));
    unchanged();
    fcm::load_module<float>(p, m, {.allow_unexpected = true});
    CHECK(m.fc1().weight().value == random_mlp<float>(3).fc1().weight().value);
  }
  SECTION("a shape mismatch, even with the same element count") {
    write_edited(p, [](fcm::SafetensorsFile& f) { f.tensors["fc1.bias"].shape = {1, 5}; });
    CHECK_THAT(format_error([&] { fcm::load_module<float>(p, m); }),
               Contains(ps) && Contains("tensor 'fc1.bias' has shape [1, 5]") && Contains("shape [5]"));
    unchanged();
  }
  SECTION("NaN and inf in a parameter") {
    write_edited(p, [](fcm::SafetensorsFile& f) {
      auto& t = f.tensors["fc2.weight"];
      const float nan = std::numeric_limits<float>::quiet_NaN();
      std::memcpy(t.data.data() + 4 * 7, &nan, 4);  // [1, 2] of [2, 5]
    });
    CHECK_THAT(format_error([&] { fcm::load_module<float>(p, m); }),
               Contains(ps) && Contains("tensor 'fc2.weight'") && Contains("non-finite value (nan) at index [1, 2]"));
    unchanged();
    write_edited(p, [](fcm::SafetensorsFile& f) {
      auto& t = f.tensors["fc1.bias"];
      const float inf = -std::numeric_limits<float>::infinity();
      std::memcpy(t.data.data(), &inf, 4);
    });
    CHECK_THAT(format_error([&] { fcm::load_module<float>(p, m); }),
               Contains("tensor 'fc1.bias'") && Contains("(-inf) at index [0]"));
  }
  SECTION("a double value that overflows float") {
    write_edited(p, [](fcm::SafetensorsFile& f) {
      Matrix<double> big = Matrix<double>::Constant(1, 2, 1e300);
      f.tensors["fc2.bias"] = fcm::TensorBytes::from_matrix(big, DType::F64, {2});
    });
    CHECK_THAT(format_error([&] { fcm::load_module<float>(p, m); }), Contains("tensor 'fc2.bias'") && Contains("(inf)"));
  }
  SECTION("save_module refuses non-finite values and keeps the previous file") {
    fcm::save_module<float>(p, m);
    const std::string old = fcm::read_file_bytes(p);
    m.fc2().bias().value(0, 1) = std::numeric_limits<float>::infinity();
    CHECK_THAT(format_error([&] { fcm::save_module<float>(p, m); }),
               Contains(ps) && Contains("tensor 'fc2.bias'") && Contains("index [1]"));
    m.fc2().bias().value(0, 1) = 3.4e38f;  // finite in float, inf in bf16
    CHECK_THAT(format_error([&] { fcm::save_module<float>(p, m, {DType::BF16, {}}); }), Contains("tensor 'fc2.bias'"));
    CHECK(fcm::read_file_bytes(p) == old);
    CHECK(dir.entry_names() == std::vector<std::string>{"ck.safetensors"});
  }
}

TEST_CASE("save_tensors / load_tensors round trip a name -> matrix map with metadata", "[io][checkpoint]") {
  TempDir dir;
  const fs::path p = dir / "opt.safetensors";
  std::map<std::string, Matrix<double>> state;
  state["adam.m.fc1.weight"] = random_values<double>(5, 3, 1.0, 1);
  state["adam.v.fc1.bias"] = random_values<double>(1, 5, 1.0, 2);
  state["step"] = Matrix<double>::Constant(1, 1, 42);
  fcm::save_tensors(p, state, {{"kind", "adamw"}}, DType::F64);
  const auto back = fcm::load_tensors<double>(p);
  CHECK(back.metadata.at("kind") == "adamw");
  REQUIRE(back.tensors.size() == 3);
  for (const auto& [n, m] : state) CHECK(back.tensors.at(n) == m);

  state["bad"] = Matrix<double>::Zero(2, 2);
  state["bad"](1, 0) = std::nan("");
  CHECK_THAT(format_error([&] { fcm::save_tensors(p, state); }), Contains(p.string()) && Contains("tensor 'bad'") && Contains("[1, 0]"));
  fcm::save_tensors(p, state, {}, DType::F32, /*allow_nonfinite=*/true);
  CHECK_THAT(format_error([&] { fcm::load_tensors<float>(p); }), Contains(p.string()) && Contains("tensor 'bad'") && Contains("[1, 0]"));
  CHECK(std::isnan(fcm::load_tensors<float>(p, true).tensors.at("bad")(1, 0)));

  // N-d tensors come back in the Parameter layout [d0, d1*...*dk].
  fcm::SafetensorsFile f;
  f.tensors["conv"] = fcm::TensorBytes::from_matrix(Matrix<float>::Ones(1, 24), DType::F32, {2, 3, 4});
  f.tensors["bias"] = fcm::TensorBytes::from_matrix(Matrix<float>::Ones(1, 4), DType::F32, {4});
  f.tensors["none"] = fcm::TensorBytes::from_matrix(Matrix<float>(0, 5), DType::F32, {0, 5});
  fcm::write_safetensors(p, f);
  const auto nd = fcm::load_tensors<float>(p);
  CHECK(nd.tensors.at("conv").rows() == 2);
  CHECK(nd.tensors.at("conv").cols() == 12);
  CHECK(nd.tensors.at("bias").rows() == 1);
  CHECK(nd.tensors.at("bias").cols() == 4);
  CHECK(nd.tensors.at("none").cols() == 5);
}

// ---- npy -------------------------------------------------------------------------------------------------

TEST_CASE("npy round trips Matrix and N-d arrays exactly, atomically", "[io][npy]") {
  TempDir dir;
  const Matrix<float> a = random_values(6, 4);
  fcm::save_npy(dir / "a.npy", a, {2, 3, 4});
  const auto m = fcm::load_npy_matrix<float>(dir / "a.npy");
  CHECK(m.shape == std::vector<Index>{2, 3, 4});
  CHECK(m.matrix == a);
  const auto arr = fcm::load_npy<double>(dir / "a.npy");
  CHECK(arr.shape == std::vector<Index>{2, 3, 4});
  CHECK(arr.data.size() == 24);
  CHECK(arr.data[5] == static_cast<double>(a(1, 1)));
  CHECK(fcm::read_npy_header(dir / "a.npy").descr == "<f4");

  Matrix<double> b(2, 3);
  b << 1, 2, 3, 4, 5, std::numbers::pi;
  fcm::save_npy(dir / "b.npy", b);
  CHECK(fcm::load_npy_matrix<double>(dir / "b.npy").matrix == b);
  CHECK(fcm::load_npy_matrix<double>(dir / "b.npy").shape == std::vector<Index>{2, 3});

  fcm::NpyArray<std::int64_t> ints{{5}, {-3, 0, 1, std::int64_t(1) << 40, 7}};
  fcm::save_npy(dir / "i.npy", ints);
  CHECK(fcm::load_npy<std::int64_t>(dir / "i.npy").data == ints.data);
  CHECK_THAT(format_error([&] { fcm::load_npy<std::int32_t>(dir / "i.npy"); }),
             Contains("i.npy") && Contains("index [3]"));
  fcm::save_npy(dir / "s.npy", Matrix<double>::Constant(1, 1, 2.5), {});
  const auto s = fcm::load_npy_matrix<double>(dir / "s.npy");
  CHECK(s.shape.empty());
  CHECK(s.matrix.rows() == 1);
  CHECK(s.matrix(0, 0) == 2.5);
  CHECK_THROWS_AS(fcm::save_npy(dir / "x.npy", b, {7}), fcm::ShapeError);
  CHECK(dir.entry_names().size() == 4);  // no temporaries left
}

TEST_CASE("npy reads numpy-made files: dtypes, 0-d, versions 2 and 3, a long header", "[io][npy][parity]") {
  const auto a = fcm::load_npy_matrix<float>(fixture("f32_2x3.npy"));
  Matrix<float> want(2, 3);
  want << 1.0f, -2.5f, 3.25f, 1e-3f, 65504.0f, -0.0f;
  CHECK(a.matrix == want);
  for (const char* v : {"f32_v2.npy", "f32_v3.npy"}) {
    INFO(v);
    CHECK(fcm::load_npy_matrix<float>(fixture(v)).matrix == want);
  }
  CHECK(fcm::read_npy_header(fixture("f32_v3.npy")).version == 3);

  const auto c = fcm::load_npy_matrix<double>(fixture("f64_2x3x4.npy"));
  CHECK(c.shape == std::vector<Index>{2, 3, 4});
  REQUIRE(c.matrix.rows() == 6);
  REQUIRE(c.matrix.cols() == 4);
  for (Index r = 0; r < 6; ++r)
    for (Index k = 0; k < 4; ++k) CHECK(c.matrix(r, k) == static_cast<double>(r * 4 + k) / 8.0);

  CHECK(fcm::load_npy<std::int64_t>(fixture("i64_5.npy")).data ==
        std::vector<std::int64_t>{-3, 0, 1, std::int64_t(1) << 40, 7});
  CHECK(fcm::load_npy<double>(fixture("i64_5.npy")).data[3] == 1099511627776.0);
  const auto i32 = fcm::load_npy_matrix<double>(fixture("i32_2x2.npy"));
  CHECK(i32.matrix(1, 1) == 2147483647.0);
  CHECK(fcm::load_npy<std::int32_t>(fixture("i32_2x2.npy")).data == std::vector<std::int32_t>{1, -2, 3, 2147483647});

  const auto s = fcm::load_npy<double>(fixture("f64_scalar.npy"));
  CHECK(s.shape.empty());
  CHECK(s.data == std::vector<double>{2.5});

  // 31 dims: a 182-byte header, which xtensor 0.24.3 on its own misreads.
  const auto l = fcm::load_npy<double>(fixture("f64_longheader.npy"));
  CHECK(l.shape.size() == 31);
  CHECK(l.data == std::vector<double>{0.5, -1.5});
  CHECK(fcm::load_npy_matrix<float>(fixture("f64_longheader.npy")).matrix.cols() == 2);
}

TEST_CASE("npy rejects malformed files, naming the file and the field", "[io][npy][errors]") {
  TempDir dir;
  const fs::path p = dir / "bad.npy";
  const std::string ps = p.string();
  fcm::save_npy(p, Matrix<double>::Ones(2, 3));
  const std::string good = fcm::read_file_bytes(p);
  const size_t hlen = static_cast<unsigned char>(good[8]) | (static_cast<unsigned char>(good[9]) << 8);
  const std::string dict = good.substr(10, hlen);
  auto with_dict = [&](std::string d, const std::string& data) {
    d.resize(std::max(d.size(), size_t(20)), ' ');
    d += '\n';
    std::string s = good.substr(0, 8);
    s += static_cast<char>(d.size() & 0xFF);
    s += static_cast<char>(d.size() >> 8);
    return s + d + data;
  };
  auto load_error = [&](const std::string& bytes) {
    write_bytes(p, bytes);
    return format_error([&] { fcm::load_npy<double>(p); });
  };
  const std::string data48(48, '\0');

  SECTION("truncated data") {
    CHECK_THAT(load_error(good.substr(0, good.size() - 8)),
               Contains(ps) && Contains("'shape' [2, 3]") && Contains("needs 48 data bytes but the file has 40"));
    CHECK_THAT(load_error(good + "xx"), Contains(ps) && Contains("the file has 50"));
  }
  SECTION("a truncated preamble and a header length lying about the size") {
    CHECK_THAT(load_error(good.substr(0, 7)), Contains(ps) && Contains("too short"));
    std::string lying = good.substr(0, 200);
    lying[8] = static_cast<char>(0xFF);
    lying[9] = static_cast<char>(0x7F);
    CHECK_THAT(load_error(lying), Contains(ps) && Contains("header length 32767") && Contains("bytes follow"));
  }
  SECTION("bad magic and versions") {
    std::string m = good;
    m[1] = 'X';
    CHECK_THAT(load_error(m), Contains(ps) && Contains("magic"));
    m = good;
    m[6] = 4;
    CHECK_THAT(load_error(m), Contains(ps) && Contains("version 4.0"));
  }
  SECTION("unsupported dtypes") {
    CHECK_THAT(format_error([&] { fcm::load_npy<double>(fixture("f8_bigendian.npy")); }),
               Contains("f8_bigendian.npy") && Contains("'descr' is '>f8'") && Contains("not supported"));
    CHECK_THAT(load_error(with_dict("{'descr': '|u1', 'fortran_order': False, 'shape': (6,), }", std::string(6, '\0'))),
               Contains(ps) && Contains("'descr' is '|u1'"));
    CHECK_THAT(format_error([&] { fcm::load_npy<std::int64_t>(fixture("f32_2x3.npy")); }),
               Contains("f32_2x3.npy") && Contains("'<f4' but integers were requested"));
  }
  SECTION("fortran order") {
    CHECK_THAT(format_error([&] { fcm::load_npy_matrix<double>(fixture("f64_fortran.npy")); }),
               Contains("f64_fortran.npy") && Contains("'fortran_order' is True"));
  }
  SECTION("malformed header dicts") {
    CHECK_THAT(load_error(with_dict("{'descr': '<f8', 'shape': (2, 3), }", data48)), Contains(ps) && Contains("'fortran_order' is missing"));
    CHECK_THAT(load_error(with_dict("{'descr': '<f8', 'fortran_order': False, 'shape': (2, 3), 'x': 1}", data48)),
               Contains(ps) && Contains("unexpected field 'x'"));
    CHECK_THAT(load_error(with_dict("{'descr': '<f8', 'fortran_order': 0, 'shape': (2, 3)}", data48)),
               Contains("'fortran_order' must be True or False"));
    CHECK_THAT(load_error(with_dict("{'descr': '<f8', 'fortran_order': False, 'shape': (2, -3)}", data48)),
               Contains(ps) && Contains("'shape' must hold non-negative integers"));
    CHECK_THAT(load_error(with_dict("{'descr': '<f8', 'fortran_order': False, 'shape': (2, 3)", data48)),
               Contains(ps) && Contains("expected ',' or '}'"));
    CHECK_THAT(load_error(with_dict("{'descr': '<f8', 'descr': '<f8', 'fortran_order': False, 'shape': (2, 3)}", data48)),
               Contains("'descr' twice"));
    // and the hand-made dict itself is fine when well-formed
    write_bytes(p, with_dict("{\"descr\": \"<f8\", \"fortran_order\": False, \"shape\": (2, 3)}", data48));
    CHECK(fcm::load_npy<double>(p).data == std::vector<double>(6, 0.0));
    CHECK(dict.find("'fortran_order': False") != std::string::npos);
  }
  SECTION("NaN where forbidden, and the option that allows it") {
    CHECK_THAT(format_error([&] { fcm::load_npy_matrix<float>(fixture("f32_nan.npy")); }),
               Contains("f32_nan.npy") && Contains("non-finite value (nan) at index [1, 2]"));
    CHECK(std::isnan(fcm::load_npy_matrix<double>(fixture("f32_nan.npy"), {.allow_nonfinite = true}).matrix(1, 2)));
    Matrix<double> big = Matrix<double>::Zero(1, 3);
    big(0, 2) = 1e300;
    fcm::save_npy(p, big);
    CHECK(fcm::load_npy<double>(p).data[2] == 1e300);
    CHECK_THAT(format_error([&] { fcm::load_npy<float>(p); }), Contains("(inf) at index [0, 2]") && Contains("after conversion"));
  }
}

// ---- atomic writes ---------------------------------------------------------------------------------------

TEST_CASE("a failed write leaves no file at the destination and no temporary file", "[io][atomic]") {
  TempDir dir;
  fcm::SafetensorsFile f;
  f.tensors["w"] = fcm::TensorBytes::from_matrix(Matrix<float>::Ones(2, 2), DType::F32);

  SECTION("abandoned without commit (e.g. an exception while writing)") {
    const fs::path dest = dir / "a.bin";
    try {
      fcm::AtomicFile af(dest);
      af.write("partial");
      CHECK(fs::exists(af.temp_path()));
      CHECK(af.temp_path().parent_path() == dest.parent_path());
      throw std::runtime_error("interrupted");
    } catch (const std::runtime_error&) {
    }
    CHECK(dir.entry_names().empty());
  }
  SECTION("the rename fails (the destination is a directory): the temporary file is removed") {
    const fs::path dest = dir / "taken";
    fs::create_directory(dest);
    CHECK_THROWS_AS(fcm::write_safetensors(dest, f), fcm::IoError);
    CHECK(fs::is_directory(dest));
    CHECK(dir.entry_names() == std::vector<std::string>{"taken"});
    CHECK_THROWS_AS(fcm::save_npy(dest, Matrix<float>::Ones(1, 1)), fcm::IoError);
    CHECK(dir.entry_names() == std::vector<std::string>{"taken"});
  }
  SECTION("the directory does not exist") {
    try {
      fcm::write_safetensors(dir / "no" / "x.safetensors", f);
      FAIL("no exception");
    } catch (const fcm::IoError& e) {
      CHECK_THAT(std::string(e.what()), Contains("x.safetensors"));
    }
    CHECK(dir.entry_names().empty());
  }
  SECTION("a successful write replaces the old file whole") {
    const fs::path dest = dir / "w.safetensors";
    fcm::write_file_atomically(dest, "old contents");
    fcm::write_safetensors(dest, f);
    CHECK(fcm::read_safetensors(dest).tensors.at("w").values<float>() == std::vector<float>(4, 1.0f));
    CHECK(dir.entry_names() == std::vector<std::string>{"w.safetensors"});
  }
}

TEST_CASE("SHA-256 gives the FIPS 180-4 test vectors, also fed in pieces and from a file", "[io][sha256]") {
  CHECK(fcm::sha256_hex("") == "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855");
  CHECK(fcm::sha256_hex("abc") == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
  const std::string two_blocks = "abcdbcdecdefdefgefghfghighijhijkijkljklmklmnlmnomnopnopq";  // 56 bytes: padding spills
  CHECK(fcm::sha256_hex(two_blocks) == "248d6a61d20638b8e5c026930c3e6039a33ce45964ff2167f6ecedd419db06c1");
  fcm::Sha256 s;
  const std::string chunk(1000, 'a');
  for (int i = 0; i < 1000; ++i) s.update(chunk);
  CHECK(s.hex() == "cdc76e5c9914fb9281a1c7e284d73e67f1809a48a497200e046d39ccc7112cd0");
  const auto file = std::filesystem::temp_directory_path() / ("fcm-sha256-" + std::to_string(::getpid()));
  {
    std::ofstream(file, std::ios::binary) << std::string(70000, 'a');  // more than one read buffer
  }
  CHECK(fcm::sha256_file(file) == fcm::sha256_hex(std::string(70000, 'a')));
  std::filesystem::remove(file);
  CHECK_THROWS_AS(fcm::sha256_file(file), fcm::IoError);
}

namespace {

void put(const fs::path& file, const std::string& bytes) {
  fs::create_directories(file.parent_path());
  std::ofstream(file, std::ios::binary) << bytes;
}
std::string get(const fs::path& file) { return fcm::read_file_bytes(file); }

// One generation of a two-file checkpoint written with StagedFiles, as TrainLoop::save does.
void commit_generation(const fs::path& dir, const std::string& tag, const std::vector<std::string>& kept = {}) {
  fcm::StagedFiles staged(dir);
  put(staged.staging() / "model.safetensors", "model " + tag);
  put(staged.staging() / "optimizer.safetensors", "optimizer " + tag);
  staged.commit(kept);
}

}  // namespace

TEST_CASE("SHA256SUMS is sha256sum's format and round-trips, and a bad line is refused naming it", "[io][checksums]") {
  const fcm::Checksums sums = {{"b.txt", fcm::sha256_hex("b")}, {"a/x.bin", fcm::sha256_hex("x")}};
  const std::string text = fcm::format_checksums(sums);
  CHECK(text == fcm::sha256_hex("x") + "  a/x.bin\n" + fcm::sha256_hex("b") + "  b.txt\n");  // sorted by name
  CHECK(fcm::parse_checksums(text, "m") == sums);
  // sha256sum -b marks binary mode with '*'; upper-case hex is the same digest.
  std::string upper = fcm::sha256_hex("b");
  for (char& c : upper) c = static_cast<char>(std::toupper(static_cast<unsigned char>(c)));
  CHECK(fcm::parse_checksums(upper + " *b.txt\r\n\n", "m").at("b.txt") == fcm::sha256_hex("b"));
  CHECK_THROWS_WITH(fcm::parse_checksums("abc  b.txt\n", "m"), Contains("m line 1") && Contains("64 hex digits"));
  CHECK_THROWS_WITH(fcm::parse_checksums(std::string(64, 'g') + "  b.txt\n", "m"), Contains("not a hex digit"));
  CHECK_THROWS_WITH(fcm::parse_checksums(fcm::sha256_hex("") + "  ../up\n", "m"), Contains("'../up' is not a relative path"));
  CHECK_THROWS_WITH(fcm::parse_checksums(fcm::sha256_hex("") + "  /abs\n", "m"), Contains("not a relative path"));
  CHECK_THROWS_WITH(fcm::parse_checksums(text + text, "m"), Contains("m line 3") && Contains("listed twice"));
}

TEST_CASE("verify_checksums names the file that was truncated, changed or never listed", "[io][checksums]") {
  TempDir tmp;
  put(tmp / "model.safetensors", "weights");
  put(tmp / "config.json", "{}");
  CHECK_FALSE(fcm::verify_checksums(tmp.path, {"model.safetensors"}, "model directory 'm'"));  // no manifest: not checked
  fcm::write_checksums(tmp.path, {"model.safetensors", "config.json"});
  CHECK(get(tmp / "SHA256SUMS") == fcm::sha256_hex("{}") + "  config.json\n" + fcm::sha256_hex("weights") + "  model.safetensors\n");
  CHECK(fcm::verify_checksums(tmp.path, {"model.safetensors", "config.json"}, "model directory 'm'"));
  put(tmp / "model.safetensors", "weight");  // truncated by one byte
  CHECK_THROWS_WITH(fcm::verify_checksums(tmp.path, {"config.json", "model.safetensors"}, "model directory 'm'"),
                    Contains("model directory 'm': ") && Contains("model.safetensors does not match its checksum") &&
                        Contains(fcm::sha256_hex("weights")));
  put(tmp / "vocabulary.json", "[]");
  CHECK_THROWS_WITH(fcm::verify_checksums(tmp.path, {"vocabulary.json"}, "w"), Contains("vocabulary.json is not listed in"));
}

TEST_CASE("StagedFiles commits a generation whole: files, SHA256SUMS and nothing left over", "[io][checksums]") {
  TempDir tmp;
  put(tmp / "config.json", "config");
  commit_generation(tmp.path, "1", {"config.json"});
  CHECK(get(tmp / "model.safetensors") == "model 1");
  CHECK(fcm::verify_checksums(tmp.path, {"model.safetensors", "optimizer.safetensors", "config.json"}, "d"));
  commit_generation(tmp.path, "2", {"config.json"});
  CHECK(get(tmp / "model.safetensors") == "model 2");
  CHECK(get(tmp / "optimizer.safetensors") == "optimizer 2");
  CHECK(fcm::read_checksums(tmp.path)->size() == 3);
  std::vector<std::string> names = tmp.entry_names();
  std::sort(names.begin(), names.end());
  CHECK(names == std::vector<std::string>{"SHA256SUMS", "config.json", "model.safetensors", "optimizer.safetensors"});
  {  // abandoned (an exception between the writes): the directory keeps generation 2, no staging left
    fcm::StagedFiles staged(tmp.path);
    put(staged.staging() / "model.safetensors", "model 3");
  }
  CHECK(get(tmp / "model.safetensors") == "model 2");
  CHECK_FALSE(fs::exists(tmp / fcm::kStagingDir));
  CHECK(fcm::verify_checksums(tmp.path, {"model.safetensors", "optimizer.safetensors"}, "d"));
}

// The states a process killed inside StagedFiles::commit leaves behind, made on disk exactly as the kill would
// leave them, then recovered: the directory must end as one whole generation, never a mix.
TEST_CASE("recover_staged_files turns every interrupted commit into one whole generation", "[io][checksums]") {
  const auto staged_gen3 = [](const fs::path& dir) {
    put(dir / fcm::kStagingDir / "model.safetensors", "model 3");
    put(dir / fcm::kStagingDir / "optimizer.safetensors", "optimizer 3");
  };
  const auto manifest_of_gen3 = [](const fs::path& dir) {
    fcm::write_file_atomically(dir / fcm::kChecksumFile,
                               fcm::format_checksums({{"model.safetensors", fcm::sha256_hex("model 3")},
                                                      {"optimizer.safetensors", fcm::sha256_hex("optimizer 3")}}));
  };
  const auto generation = [](const fs::path& dir) {
    CHECK_FALSE(fs::exists(dir / fcm::kStagingDir));
    CHECK(fcm::verify_checksums(dir, {"model.safetensors", "optimizer.safetensors"}, "d"));
    const std::string m = get(dir / "model.safetensors"), o = get(dir / "optimizer.safetensors");
    CHECK(m.back() == o.back());
    return m.back();
  };
  SECTION("killed while staging (before the commit point): the previous generation stays") {
    TempDir tmp;
    commit_generation(tmp.path, "2");
    put(tmp / fcm::kStagingDir / "model.safetensors", "model 3");
    put(tmp / fcm::kStagingDir / "optimizer.safetensors.tmp.123.0", "optim");  // a writer killed mid-file
    CHECK_FALSE(fcm::recover_staged_files(tmp.path));
    CHECK(generation(tmp.path) == '2');
  }
  SECTION("killed after staging, before SHA256SUMS was replaced: the previous generation stays") {
    TempDir tmp;
    commit_generation(tmp.path, "2");
    staged_gen3(tmp.path);
    put(tmp / "SHA256SUMS.tmp.123.4", "half a manifest");
    CHECK_FALSE(fcm::recover_staged_files(tmp.path));
    CHECK(generation(tmp.path) == '2');
    CHECK(tmp.entry_count() == 3);  // the dead writer's temporary is gone
  }
  SECTION("killed right after the commit point, before any rename: rolled forward") {
    TempDir tmp;
    commit_generation(tmp.path, "2");
    staged_gen3(tmp.path);
    manifest_of_gen3(tmp.path);
    CHECK(fcm::recover_staged_files(tmp.path));
    CHECK(generation(tmp.path) == '3');
  }
  SECTION("killed between the renames: rolled forward") {
    TempDir tmp;
    commit_generation(tmp.path, "2");
    staged_gen3(tmp.path);
    manifest_of_gen3(tmp.path);
    fs::rename(tmp / fcm::kStagingDir / "model.safetensors", tmp / "model.safetensors");
    CHECK(fcm::recover_staged_files(tmp.path));
    CHECK(generation(tmp.path) == '3');
  }
  SECTION("the first checkpoint killed before its commit: nothing is left to load") {
    TempDir tmp;
    staged_gen3(tmp.path);
    CHECK_FALSE(fcm::recover_staged_files(tmp.path));
    CHECK(tmp.entry_count() == 0);
  }
  SECTION("a staged file that matches no line (a corrupt staging): dropped, the committed generation stays") {
    TempDir tmp;
    commit_generation(tmp.path, "2");
    staged_gen3(tmp.path);
    manifest_of_gen3(tmp.path);
    put(tmp / fcm::kStagingDir / "optimizer.safetensors", "optimizer 3 but cut");
    CHECK_FALSE(fcm::recover_staged_files(tmp.path));
    CHECK_FALSE(fs::exists(tmp / fcm::kStagingDir));
    // SHA256SUMS is generation 3's but the files are 2's: loading refuses instead of mixing.
    CHECK_THROWS_WITH(fcm::verify_checksums(tmp.path, {"model.safetensors"}, "d"), Contains("does not match its checksum"));
  }
}
