// Words for the learned text encoder: a caption tokenizer and a Vocabulary built from training captions,
// saved as JSON next to the model (docs/text.md).
//
// Tokenizer (tokenize_caption). A word is a maximal run of word characters: ASCII letters (lower-cased),
// digits, and every well-formed UTF-8 character beyond ASCII not listed below, so "café" stays one word
// (only ASCII is lower-cased). An apostrophe between two word characters belongs to the word ("someone's",
// "don't": a possessive is one word, not "someone" + "s"); anywhere else it separates. The curly
// apostrophes U+2018 / U+2019 count as "'". Everything else separates words and is dropped: spaces, ASCII
// punctuation, hyphens ("bye-bye" -> "bye", "bye"), the rest of U+2000..U+203F (dashes, curly quotes,
// ellipsis, special spaces), U+00A0, and bytes that are not well-formed UTF-8 (so every word is valid
// UTF-8 and a vocabulary always saves as JSON).
//
// Ids. 0 = <pad>, 1 = <unk>, 2 = <bos>, then the words of the training captions seen at least min_count
// times, most frequent first, ties in byte order (so a vocabulary is the same on every platform). A caption
// encodes as <bos> w1 w2 ... with unknown words as <unk>, truncated to max_tokens ids (the <bos> counts:
// the first max_tokens - 1 words are kept). <bos> gives every sample a valid token at position 0, so the
// encoder's attention and the flow head's pooling never see an empty sample. A caption without a word (""
// or "!!") is an error, not an empty sample: it is a data bug, and the unconditional branch of
// classifier-free guidance zeroes the features instead of encoding an empty caption.
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/io/atomic_file.hpp"

#include <nlohmann/json.hpp>

#include <algorithm>
#include <filesystem>
#include <map>
#include <stdexcept>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI::text {

namespace detail {

enum class CharKind { Word, Apostrophe, Separator };

// Length of the well-formed UTF-8 sequence starting at s[i] (RFC 3629: no overlong forms, no surrogates,
// nothing above U+10FFFF), or 0. Ill-formed bytes separate words, so every token is valid UTF-8 and a
// vocabulary always saves as JSON.
inline size_t utf8_length(std::string_view s, size_t i) {
  const auto c = static_cast<unsigned char>(s[i]);
  size_t len = 0;
  unsigned char lo = 0x80, hi = 0xBF;  // allowed range of the second byte
  if (c >= 0xC2 && c <= 0xDF) len = 2;
  else if (c >= 0xE0 && c <= 0xEF) {
    len = 3;
    if (c == 0xE0) lo = 0xA0;
    if (c == 0xED) hi = 0x9F;
  } else if (c >= 0xF0 && c <= 0xF4) {
    len = 4;
    if (c == 0xF0) lo = 0x90;
    if (c == 0xF4) hi = 0x8F;
  } else {
    return 0;
  }
  if (i + len > s.size()) return 0;
  for (size_t k = 1; k < len; ++k) {
    const auto b = static_cast<unsigned char>(s[i + k]);
    if (b < (k == 1 ? lo : 0x80) || b > (k == 1 ? hi : 0xBF)) return 0;
  }
  return len;
}

// What starts at s[i], and how many bytes it spans.
inline std::pair<CharKind, size_t> classify(std::string_view s, size_t i) {
  const auto c = static_cast<unsigned char>(s[i]);
  if (c < 0x80) {
    if ((c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9')) return {CharKind::Word, 1};
    return {c == '\'' ? CharKind::Apostrophe : CharKind::Separator, 1};
  }
  // U+2000..U+203F is E2 80 80..BF; U+2018 / U+2019 are E2 80 98 / 99.
  if (c == 0xE2 && i + 2 < s.size() && static_cast<unsigned char>(s[i + 1]) == 0x80) {
    const auto c2 = static_cast<unsigned char>(s[i + 2]);
    if (c2 >= 0x80 && c2 <= 0xBF) return {c2 == 0x98 || c2 == 0x99 ? CharKind::Apostrophe : CharKind::Separator, 3};
  }
  if (c == 0xC2 && i + 1 < s.size() && static_cast<unsigned char>(s[i + 1]) == 0xA0) return {CharKind::Separator, 2};
  const size_t len = utf8_length(s, i);
  return {len == 0 ? CharKind::Separator : CharKind::Word, len == 0 ? 1 : len};
}

}  // namespace detail

// The words of a caption, lower-cased, in order (see the top of this file for the rules).
inline std::vector<std::string> tokenize_caption(std::string_view caption) {
  std::vector<std::string> words;
  std::string word;
  for (size_t i = 0; i < caption.size();) {
    const auto [kind, len] = detail::classify(caption, i);
    if (kind == detail::CharKind::Word) {
      for (size_t k = 0; k < len; ++k) {
        const char ch = caption[i + k];
        word += (ch >= 'A' && ch <= 'Z') ? static_cast<char>(ch - 'A' + 'a') : ch;
      }
    } else if (kind == detail::CharKind::Apostrophe && !word.empty() && i + len < caption.size() &&
               detail::classify(caption, i + len).first == detail::CharKind::Word) {
      word += '\'';
    } else if (!word.empty()) {
      words.push_back(std::move(word));
      word.clear();
    }
    i += len;
  }
  if (!word.empty()) words.push_back(std::move(word));
  return words;
}

struct VocabularyConfig {
  Index min_count = 1;    // a word seen fewer times in the training captions maps to <unk>
  Index max_words = 0;    // keep only the most frequent words; 0 = all that pass min_count
  Index max_tokens = 64;  // ids per caption, <bos> included; longer captions are truncated
};

// What a caption loses to a vocabulary: the words encode() reads as <unk> (in order of first appearance,
// each once) and how many of the words it reads it knows. A prompt with read > 0 and known == 0 carries no
// text at all into the model.
struct WordCoverage {
  std::vector<std::string> unknown;
  Index known = 0;  // words read and in the vocabulary (repeats counted)
  Index read = 0;   // words read: at most max_tokens - 1, the rest is truncated
  bool knows_nothing() const { return read > 0 && known == 0; }
  std::string unknown_text() const {  // 'w1', 'w2', ...
    std::string words;
    for (const std::string& w : unknown) words += (words.empty() ? "'" : ", '") + w + "'";
    return words;
  }
};

inline std::string no_known_word_message(std::string_view caption, const WordCoverage& c) {
  return "the prompt '" + std::string(caption) + "' has no word the model knows (" + c.unknown_text() +
         (c.unknown.size() == 1 ? " is" : " are") +
         " not in its vocabulary, stage3/vocabulary.json: the words of its training captions)";
}

// Token ids of a batch in the layout of the features: ids[b*L + t] is token t of caption b, padded positions
// hold <pad>; pad.time = L, pad.lengths = each caption's token count.
struct TokenBatch {
  std::vector<Index> ids;  // [B*L]
  Padding pad;
};

class Vocabulary {
 public:
  static constexpr Index pad_id = 0;
  static constexpr Index unk_id = 1;
  static constexpr Index bos_id = 2;
  static constexpr Index first_word_id = 3;
  static constexpr std::string_view format_name = "fcm-vocabulary";
  static constexpr int format_version = 1;

  static const std::vector<std::string>& reserved_tokens() {
    static const std::vector<std::string> r = {"<pad>", "<unk>", "<bos>"};
    return r;
  }

  // Only the reserved tokens.
  Vocabulary() : Vocabulary(std::vector<std::string>{}) {}

  // words[i] gets id first_word_id + i. Each must be a word tokenize_caption produces (lower case, no
  // separator) and appear once; max_tokens >= 2 (<bos> and one word). Throws ConfigError.
  explicit Vocabulary(std::vector<std::string> words, Index max_tokens = VocabularyConfig{}.max_tokens)
      : max_tokens_(max_tokens) {
    if (max_tokens < 2)
      throw ConfigError("Vocabulary: max_tokens must be >= 2 (<bos> and one word), got " +
                                  std::to_string(max_tokens));
    tokens_ = reserved_tokens();
    tokens_.reserve(tokens_.size() + words.size());
    for (size_t i = 0; i < words.size(); ++i) {
      const std::string& w = words[i];
      const auto toks = tokenize_caption(w);
      if (toks.size() != 1 || toks[0] != w)
        throw ConfigError("Vocabulary: word " + std::to_string(i) + " '" + w +
                                    "' is not one lower-case word as tokenize_caption produces it");
      const Index id = first_word_id + static_cast<Index>(i);
      if (!index_.emplace(w, id).second) throw ConfigError("Vocabulary: word '" + w + "' appears twice");
      tokens_.push_back(std::move(words[i]));
    }
  }

  // The words of `captions` seen at least cfg.min_count times, most frequent first, ties in byte order.
  static Vocabulary build(const std::vector<std::string>& captions, const VocabularyConfig& cfg = {}) {
    if (cfg.min_count < 1) throw ConfigError("Vocabulary::build: min_count must be >= 1, got " + std::to_string(cfg.min_count));
    if (cfg.max_words < 0) throw ConfigError("Vocabulary::build: max_words must be >= 0 (0 = all), got " + std::to_string(cfg.max_words));
    std::map<std::string, Index> counts;
    for (const auto& c : captions)
      for (auto& w : tokenize_caption(c)) ++counts[std::move(w)];
    std::vector<std::pair<std::string, Index>> kept;
    for (auto& [w, n] : counts)
      if (n >= cfg.min_count) kept.emplace_back(w, n);
    std::stable_sort(kept.begin(), kept.end(), [](const auto& a, const auto& b) { return a.second > b.second; });
    if (cfg.max_words > 0 && static_cast<Index>(kept.size()) > cfg.max_words) kept.resize(static_cast<size_t>(cfg.max_words));
    std::vector<std::string> words;
    words.reserve(kept.size());
    for (auto& kv : kept) words.push_back(std::move(kv.first));
    return Vocabulary(std::move(words), cfg.max_tokens);
  }

  Index size() const { return static_cast<Index>(tokens_.size()); }  // reserved tokens included
  Index max_tokens() const { return max_tokens_; }

  bool contains(std::string_view word) const { return index_.find(word) != index_.end(); }
  Index id(std::string_view word) const {
    const auto it = index_.find(word);
    return it == index_.end() ? unk_id : it->second;
  }
  const std::string& token(Index id) const {
    if (id < 0 || id >= size())
      throw std::out_of_range("Vocabulary::token: id " + std::to_string(id) + " outside [0, " + std::to_string(size()) + ")");
    return tokens_[static_cast<size_t>(id)];
  }
  const std::vector<std::string>& tokens() const { return tokens_; }  // id -> token, reserved first

  // <bos> w1 ... as ids, at most max_tokens of them. Throws ConfigError for a caption without words.
  std::vector<Index> encode(std::string_view caption) const {
    const auto words = words_read(caption);
    if (words.empty())
      throw ConfigError("Vocabulary::encode: caption '" + std::string(caption) +
                                  "' has no word (a caption needs at least one)");
    std::vector<Index> ids;
    ids.reserve(words.size() + 1);
    ids.push_back(bos_id);
    for (const std::string& w : words) ids.push_back(id(w));
    return ids;
  }

  WordCoverage coverage(std::string_view caption) const {
    const auto words = words_read(caption);
    WordCoverage c;
    c.read = static_cast<Index>(words.size());
    for (const std::string& w : words) {
      if (contains(w))
        ++c.known;
      else if (std::find(c.unknown.begin(), c.unknown.end(), w) == c.unknown.end())
        c.unknown.push_back(w);
    }
    return c;
  }

  // The captions padded to a common length: time = 0 takes the longest caption's token count, a larger
  // time pads every caption to it (a fixed shape for every batch).
  TokenBatch batch(const std::vector<std::string>& captions, Index time = 0) const {
    if (captions.empty()) throw ConfigError("Vocabulary::batch: no captions");
    if (time < 0) throw ConfigError("Vocabulary::batch: time must be >= 0 (0 = longest), got " + std::to_string(time));
    std::vector<std::vector<Index>> per(captions.size());
    std::vector<Index> lengths(captions.size());
    Index longest = 0;
    for (size_t b = 0; b < captions.size(); ++b) {
      try {
        per[b] = encode(captions[b]);
      } catch (const ConfigError& e) {
        throw ConfigError(std::string(e.what()) + " (caption " + std::to_string(b) + " of the batch)");
      }
      lengths[b] = static_cast<Index>(per[b].size());
      longest = std::max(longest, lengths[b]);
    }
    if (time == 0) time = longest;
    if (time < longest)
      throw ConfigError("Vocabulary::batch: time " + std::to_string(time) + " is shorter than the longest caption (" +
                                  std::to_string(longest) + " tokens)");
    TokenBatch out;
    out.ids.assign(captions.size() * static_cast<size_t>(time), pad_id);
    for (size_t b = 0; b < per.size(); ++b) std::copy(per[b].begin(), per[b].end(), out.ids.begin() + static_cast<std::ptrdiff_t>(b * static_cast<size_t>(time)));
    out.pad = Padding(time, std::move(lengths));
    return out;
  }

  // {"format": "fcm-vocabulary", "version": 1, "max_tokens": 64, "tokens": ["<pad>", "<unk>", "<bos>", ...]}:
  // the id -> token table itself.
  nlohmann::json to_json() const {
    return {{"format", format_name}, {"version", format_version}, {"max_tokens", max_tokens_}, {"tokens", tokens_}};
  }

  // `source` names the file in messages; every failure is a FormatError naming it and the field.
  static Vocabulary from_json(const nlohmann::json& j, const std::string& source = "<json>") {
    const std::string where = "vocabulary " + source + ": ";
    auto fail = [&](const std::string& what) -> Vocabulary { throw FormatError(where + what); };
    if (!j.is_object()) return fail("the top level must be a JSON object");
    for (auto it = j.begin(); it != j.end(); ++it)
      if (it.key() != "format" && it.key() != "version" && it.key() != "max_tokens" && it.key() != "tokens")
        return fail("unknown field '" + it.key() + "' (expected format, version, max_tokens, tokens)");
    if (!j.contains("format") || !j["format"].is_string() || j["format"].get<std::string>() != format_name)
      return fail("field 'format' must be \"" + std::string(format_name) + "\"");
    if (!j.contains("version") || !j["version"].is_number_integer() || j["version"].get<long long>() != format_version)
      return fail("field 'version' must be " + std::to_string(format_version));
    if (!j.contains("max_tokens") || !j["max_tokens"].is_number_integer() || j["max_tokens"].get<long long>() < 2)
      return fail("field 'max_tokens' must be an integer >= 2");
    if (!j.contains("tokens") || !j["tokens"].is_array()) return fail("field 'tokens' must be an array of strings");
    const auto& t = j["tokens"];
    const auto& reserved = reserved_tokens();
    if (t.size() < reserved.size()) return fail("field 'tokens' must start with \"<pad>\", \"<unk>\", \"<bos>\"");
    std::vector<std::string> words;
    for (size_t i = 0; i < t.size(); ++i) {
      if (!t[i].is_string()) return fail("field 'tokens'[" + std::to_string(i) + "] is not a string");
      std::string s = t[i].get<std::string>();
      if (i < reserved.size()) {
        if (s != reserved[i])
          return fail("field 'tokens'[" + std::to_string(i) + "] is '" + s + "', expected the reserved token '" + reserved[i] + "'");
      } else {
        words.push_back(std::move(s));
      }
    }
    try {
      return Vocabulary(std::move(words), j["max_tokens"].get<Index>());
    } catch (const ConfigError& e) {
      std::string what = e.what();
      if (what.rfind("Vocabulary: ", 0) == 0) what.erase(0, 12);
      return fail("field 'tokens': " + what);
    }
  }

  void save(const std::filesystem::path& path) const { write_file_atomically(path, to_json().dump(1) + "\n"); }

  // Throws IoError when the file cannot be read, FormatError when it is not a valid vocabulary.
  static Vocabulary load(const std::filesystem::path& path) { return parse(read_file_bytes(path), "'" + path.string() + "'"); }

  // The same from the file's bytes; `source` names it in messages.
  static Vocabulary parse(std::string_view bytes, const std::string& source) {
    nlohmann::json j;
    try {
      j = nlohmann::json::parse(bytes);
    } catch (const nlohmann::json::exception& e) {
      throw FormatError("vocabulary " + source + ": not valid JSON: " + e.what());
    }
    return from_json(j, source);
  }

  friend bool operator==(const Vocabulary& a, const Vocabulary& b) {
    return a.max_tokens_ == b.max_tokens_ && a.tokens_ == b.tokens_;
  }

 private:
  // The words encode() reads: the caption's first max_tokens - 1 (the <bos> takes one id).
  std::vector<std::string> words_read(std::string_view caption) const {
    auto words = tokenize_caption(caption);
    if (static_cast<Index>(words.size()) > max_tokens_ - 1) words.resize(static_cast<size_t>(max_tokens_ - 1));
    return words;
  }

  std::vector<std::string> tokens_;
  std::map<std::string, Index, std::less<>> index_;  // word -> id; std::less<> finds by string_view
  Index max_tokens_ = VocabularyConfig{}.max_tokens;
};

}  // namespace fcm::text
