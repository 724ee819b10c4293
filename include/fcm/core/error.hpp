// The exceptions fcm throws for a problem the caller can fix (docs/conventions.md, "Errors").
//
// One base, `fcm::Error`, so that an application catches everything fcm reports with one handler, and four
// kinds under it, so that it can tell misuse from bad settings, bad files and a refusing operating system.
// Every message names what was wrong (the function or file, the field, the index) and what was expected.
//
// What is not here, on purpose: std::logic_error for a broken internal invariant (a bug in fcm, not the
// caller's doing), std::out_of_range from index-style accessors (as std::vector::at), std::bad_alloc.
#pragma once

#include "fcm/core/abi.hpp"

#include <cstddef>
#include <functional>
#include <iterator>
#include <stdexcept>
#include <string>
#include <string_view>

namespace fcm::inline FCM_ABI {

struct Error : std::runtime_error {
  using std::runtime_error::runtime_error;
};

// A tensor or sequence argument breaks its contract: wrong shape, mismatched batch, a non-finite value, an
// inconsistent skeleton. Usually a programming error in the caller.
struct ShapeError : Error {
  using Error::Error;
};

// A setting is out of its range, unknown, or contradicts another: a config key, an option, a name that
// selects a component, a run recorded with a different composition than the one loading it.
struct ConfigError : Error {
  using Error::Error;
};

// The contents of a file are malformed or violate a contract (bad header, out-of-range offsets, NaN in a
// parameter, a missing tensor...). The message names the file, the tensor or field, and what was expected.
struct FormatError : Error {
  using Error::Error;
};

// A computation produced NaN or infinity where a finite value is required: a training loss or gradient (the
// step and the tensor are named, and training stops before the update), or a generated motion.
struct NumericalError : Error {
  using Error::Error;
};

// The operating system refused: a file could not be opened, read, written, synced or renamed.
struct IoError : Error {
  using Error::Error;
};

// "a, b or c": the choices a message lists after "expected"; name(choice) gives each one's text.
template <class Choices, class Name = std::identity>
std::string choices_text(const Choices& choices, Name name = {}) {
  const std::size_t n = std::size(choices);
  std::string s;
  std::size_t i = 0;
  for (const auto& c : choices) {
    if (i > 0) s += i + 1 == n ? " or " : ", ";
    s += std::string_view(name(c));
    ++i;
  }
  return s;
}

}  // namespace fcm
