// Text encoders: tokenizer and Vocabulary (rules, truncation, JSON round trip and corrupt files), the learned
// WordTextEncoder (shapes, padding, gradients in double, word dropout, a short training run) and
// PrecomputedFeatures (store round trip, lookup, padding, every error).
#include <fcm/core.hpp>
#include <fcm/data/captions.hpp>
#include <fcm/io/npy.hpp>
#include <fcm/testing/gradcheck.hpp>
#include <fcm/text/concepts.hpp>
#include <fcm/text/precomputed.hpp>
#include <fcm/text/vocabulary.hpp>
#include <fcm/text/word_encoder.hpp>

#include <catch2/catch.hpp>

#include "support/temp_dir.hpp"

#include <fstream>
#include <set>

using fcm::Index;
using fcm::Matrix;
using fcm::Padding;
using fcm::text::PrecomputedFeatures;
using fcm::text::tokenize_caption;
using fcm::text::Vocabulary;
using fcm::text::WordCoverage;
using fcm::text::WordTextEncoder;
using fcm::text::no_known_word_message;
using Words = std::vector<std::string>;

// ---- the slot's contract ---------------------------------------------------------------------------------

namespace {
struct NoDim {  // encode() but no dim(): not a TextEncoder
  using Scalar = float;
  fcm::text::TextFeatures<float> encode(const std::vector<std::string>&) const { return {}; }
};
struct WrongFeatures {  // encode() returns a bare matrix
  using Scalar = float;
  Matrix<float> encode(const std::vector<std::string>&) const { return {}; }
  Index dim() const { return 1; }
};
}  // namespace

static_assert(fcm::text::TextEncoder<WordTextEncoder<float>>);
static_assert(fcm::text::TextEncoder<WordTextEncoder<double>>);
static_assert(fcm::text::TextEncoder<PrecomputedFeatures<float>>);
static_assert(fcm::text::TextEncoder<PrecomputedFeatures<double>>);
static_assert(fcm::text::TrainableTextEncoder<WordTextEncoder<float>>);
static_assert(fcm::text::TrainableTextEncoder<PrecomputedFeatures<float>>);
static_assert(fcm::text::check_trainable_text_encoder<WordTextEncoder<double>>());
static_assert(fcm::text::check_trainable_text_encoder<PrecomputedFeatures<double>>());
static_assert(!fcm::text::TextEncoder<NoDim>);
static_assert(!fcm::text::TextEncoder<WrongFeatures>);
static_assert(!fcm::text::TextEncoder<int>);
static_assert(!fcm::text::TrainableTextEncoder<WrongFeatures>);

// ---- tokenizer -------------------------------------------------------------------------------------------

TEST_CASE("Tokenizer lower-cases and drops punctuation", "[text]") {
  CHECK(tokenize_caption("A Person WALKS forward, then turns left!") == Words{"a", "person", "walks", "forward", "then", "turns", "left"});
  CHECK(tokenize_caption("  walks\tforward\n\n") == Words{"walks", "forward"});
  CHECK(tokenize_caption("(runs); jumps... \"quickly\"") == Words{"runs", "jumps", "quickly"});
}

TEST_CASE("Tokenizer keeps apostrophes only inside words", "[text]") {
  CHECK(tokenize_caption("calls out to get someone's attention") == Words{"calls", "out", "to", "get", "someone's", "attention"});
  CHECK(tokenize_caption("don't stop") == Words{"don't", "stop"});
  CHECK(tokenize_caption("'quoted' the runners' rock''n") == Words{"quoted", "the", "runners", "rock", "n"});
  CHECK(tokenize_caption("someone\xE2\x80\x99s arm") == Words{"someone's", "arm"});  // U+2019
}

TEST_CASE("Tokenizer splits hyphens and keeps digits", "[text]") {
  CHECK(tokenize_caption("waves bye-bye, then a 90-degree turn") == Words{"waves", "bye", "bye", "then", "a", "90", "degree", "turn"});
}

TEST_CASE("Tokenizer keeps UTF-8 words whole and separates on UTF-8 punctuation and bad bytes", "[text]") {
  CHECK(tokenize_caption("Caf\xC3\xA9 na\xC3\xAFve") == Words{"caf\xC3\xA9", "na\xC3\xAFve"});
  CHECK(tokenize_caption("walks\xE2\x80\x94runs\xE2\x80\xA6 \xE2\x80\x9C" "fast\xE2\x80\x9D") == Words{"walks", "runs", "fast"});  // em dash, ellipsis, quotes
  CHECK(tokenize_caption("a\xC2\xA0" "b") == Words{"a", "b"});  // no-break space
  CHECK(tokenize_caption("ab\xFF" "cd \xC3") == Words{"ab", "cd"});  // invalid byte, truncated sequence
  CHECK(tokenize_caption("\xED\xA0\x80x") == Words{"x"});  // an encoded surrogate is not UTF-8
}

TEST_CASE("Tokenizer gives no word for an empty or punctuation-only caption", "[text]") {
  CHECK(tokenize_caption("").empty());
  CHECK(tokenize_caption(" ,.!? - ' ").empty());
}

// ---- vocabulary ------------------------------------------------------------------------------------------

TEST_CASE("Vocabulary reserves pad, unk and bos and orders words by count then bytes", "[text]") {
  const Vocabulary v = Vocabulary::build({"b a", "A c", "a B"});
  CHECK(v.tokens() == Words{"<pad>", "<unk>", "<bos>", "a", "b", "c"});
  CHECK(v.size() == 6);
  CHECK(v.id("a") == 3);
  CHECK(v.id("c") == 5);
  CHECK(v.id("zebra") == Vocabulary::unk_id);
  CHECK(v.id("<pad>") == Vocabulary::unk_id);  // reserved tokens are not words
  CHECK(v.token(Vocabulary::pad_id) == "<pad>");
  CHECK(v.token(Vocabulary::unk_id) == "<unk>");
  CHECK(v.token(Vocabulary::bos_id) == "<bos>");
  CHECK_THROWS_AS(v.token(6), std::out_of_range);
}

TEST_CASE("Vocabulary min_count and max_words drop rare words to unk", "[text]") {
  const Words captions{"b a", "a c", "a b"};
  CHECK(Vocabulary::build(captions, {2, 0, 64}).tokens() == Words{"<pad>", "<unk>", "<bos>", "a", "b"});
  CHECK(Vocabulary::build(captions, {1, 1, 64}).tokens() == Words{"<pad>", "<unk>", "<bos>", "a"});
  CHECK(Vocabulary::build(captions, {2, 0, 64}).encode("c a") == std::vector<Index>{Vocabulary::bos_id, Vocabulary::unk_id, 3});
  CHECK_THROWS_AS(Vocabulary::build(captions, {0, 0, 64}), fcm::ConfigError);
  CHECK_THROWS_AS(Vocabulary::build(captions, {1, -1, 64}), fcm::ConfigError);
  CHECK_THROWS_AS(Vocabulary::build(captions, {1, 0, 1}), fcm::ConfigError);
}

TEST_CASE("Vocabulary encodes bos then words, case-insensitive, unknown words as unk", "[text]") {
  const Vocabulary v = Vocabulary::build({"a person walks", "a person runs"});
  const auto ids = v.encode("A PERSON flies, walks!");
  CHECK(ids == std::vector<Index>{Vocabulary::bos_id, v.id("a"), v.id("person"), Vocabulary::unk_id, v.id("walks")});
}

TEST_CASE("Vocabulary truncates a long caption to max_tokens ids, bos included", "[text]") {
  const Vocabulary v = Vocabulary::build({"a b c d e f"}, {1, 0, 4});
  CHECK(v.max_tokens() == 4);
  CHECK(v.encode("a b c d e f") == std::vector<Index>{Vocabulary::bos_id, v.id("a"), v.id("b"), v.id("c")});
  CHECK(v.encode("f") == std::vector<Index>{Vocabulary::bos_id, v.id("f")});
}

TEST_CASE("Vocabulary coverage lists the unknown words encode reads, once each, and counts the known ones", "[text]") {
  const Vocabulary v = Vocabulary::build({"a person walks", "a person runs"}, {1, 0, 6});
  const WordCoverage c = v.coverage("A person flies, flies and walks");
  CHECK(c.read == 5);  // max_tokens 6: <bos> and the first 5 words ("walks" is cut off)
  CHECK(c.known == 2);
  CHECK(c.unknown == std::vector<std::string>{"flies", "and"});
  CHECK_FALSE(c.knows_nothing());
  const WordCoverage none = v.coverage("zebras gallop");
  CHECK(none.knows_nothing());
  CHECK(none.unknown == std::vector<std::string>{"zebras", "gallop"});
  CHECK(v.coverage("a person walks").unknown.empty());
  CHECK_FALSE(v.coverage("!!").knows_nothing());  // no word at all is encode's error, not this one
  CHECK_THAT(no_known_word_message("zebras gallop", none),
             Catch::Contains("'zebras gallop'") && Catch::Contains("'zebras', 'gallop' are not in its vocabulary"));
}

TEST_CASE("Vocabulary rejects a caption without words, naming it", "[text]") {
  const Vocabulary v = Vocabulary::build({"a person walks"});
  CHECK_THROWS_WITH(v.encode(""), Catch::Contains("has no word"));
  CHECK_THROWS_WITH(v.encode("?!"), Catch::Contains("'?!'"));
  CHECK_THROWS_WITH(v.batch({"a person", "--"}), Catch::Contains("caption 1 of the batch"));
  CHECK_THROWS_AS(v.batch({}), fcm::ConfigError);
}

TEST_CASE("Vocabulary batch pads with pad ids to the longest caption or a fixed time", "[text]") {
  const Vocabulary v = Vocabulary::build({"a person walks forward", "a person"});
  const auto b = v.batch({"a person", "a person walks forward", "walks"});
  CHECK(b.pad.time == 5);
  CHECK(b.pad.lengths == std::vector<Index>{3, 5, 2});
  const Index p = Vocabulary::pad_id, s = Vocabulary::bos_id;
  CHECK(b.ids == std::vector<Index>{s, v.id("a"), v.id("person"), p, p,                                  //
                                    s, v.id("a"), v.id("person"), v.id("walks"), v.id("forward"),        //
                                    s, v.id("walks"), p, p, p});
  const auto fixed = v.batch({"walks"}, 4);
  CHECK(fixed.pad.time == 4);
  CHECK(fixed.ids == std::vector<Index>{s, v.id("walks"), p, p});
  CHECK_THROWS_WITH(v.batch({"a person walks"}, 3), Catch::Contains("shorter than the longest caption"));
}

TEST_CASE("Vocabulary constructor rejects words the tokenizer cannot produce and duplicates", "[text]") {
  CHECK_NOTHROW(Vocabulary(Words{"a", "someone's", "caf\xC3\xA9"}));
  CHECK_THROWS_WITH(Vocabulary(Words{"Hello"}), Catch::Contains("'Hello'"));
  CHECK_THROWS_AS(Vocabulary(Words{"two words"}), fcm::ConfigError);
  CHECK_THROWS_AS(Vocabulary(Words{""}), fcm::ConfigError);
  CHECK_THROWS_AS(Vocabulary(Words{"<unk>"}), fcm::ConfigError);
  CHECK_THROWS_WITH(Vocabulary(Words{"a", "a"}), Catch::Contains("twice"));
}

TEST_CASE("Vocabulary covers every word of the Bandai captions it was built from", "[text]") {
  const fcm::data::CaptionGenerator gen(7);
  Words captions;
  for (const auto& c : fcm::data::content_phrasings())
    for (const auto& s : fcm::data::style_phrasings())
      for (std::uint64_t variant = 0; variant < 3; ++variant) captions.push_back(gen(c.label + "_" + s.label, c.label, s.label, variant));
  const Vocabulary v = Vocabulary::build(captions);
  CHECK(v.contains("someone"));
  CHECK(v.contains("left"));
  CHECK(v.contains("right"));
  Index longest = 0;
  for (const auto& c : captions) {
    const auto ids = v.encode(c);
    longest = std::max(longest, static_cast<Index>(ids.size()));
    for (Index id : ids) REQUIRE(id != Vocabulary::unk_id);
  }
  CHECK(longest < v.max_tokens());  // the default max_tokens never truncates a Bandai caption
}

TEST_CASE("Vocabulary JSON round trip through an atomic file", "[text][io]") {
  fcm::test::TempDir dir("fcm-text");
  const Vocabulary v = Vocabulary::build({"a person's arm waves", "caf\xC3\xA9 walks", "a person walks"}, {1, 0, 20});
  v.save(dir / "vocab.json");
  CHECK(dir.entry_names() == Words{"vocab.json"});  // no temporary file left
  const Vocabulary back = Vocabulary::load(dir / "vocab.json");
  CHECK(back == v);
  CHECK(back.max_tokens() == 20);
  CHECK(back.id("person's") == v.id("person's"));
  CHECK(back.encode("A café walks") == v.encode("A café walks"));
}

TEST_CASE("Vocabulary load names the file and the field of a corrupt vocabulary", "[text][io]") {
  fcm::test::TempDir dir("fcm-text");
  const auto path = dir / "vocab.json";
  const std::string file = path.string();
  auto load_text = [&](const std::string& text) {
    std::ofstream(path, std::ios::binary) << text;
    return Vocabulary::load(path);
  };
  const std::string head = R"("format": "fcm-vocabulary", "version": 1, "max_tokens": 8, )";
  CHECK_THROWS_AS(Vocabulary::load(dir / "missing.json"), fcm::IoError);
  CHECK_THROWS_WITH(load_text("{\"format\": "), Catch::Contains(file) && Catch::Contains("not valid JSON"));
  CHECK_THROWS_WITH(load_text("[1, 2]"), Catch::Contains(file) && Catch::Contains("JSON object"));
  CHECK_THROWS_WITH(load_text(R"({"format": "other", "version": 1, "max_tokens": 8, "tokens": []})"),
                    Catch::Contains(file) && Catch::Contains("'format'"));
  CHECK_THROWS_WITH(load_text(R"({"format": "fcm-vocabulary", "version": 2, "max_tokens": 8, "tokens": []})"),
                    Catch::Contains("'version'"));
  CHECK_THROWS_WITH(load_text("{" + head + "\"tokens\": [\"<pad>\", \"<unk>\", \"<bos>\"], \"extra\": 1}"),
                    Catch::Contains("unknown field 'extra'"));
  CHECK_THROWS_WITH(load_text(R"({"format": "fcm-vocabulary", "version": 1, "max_tokens": 1, "tokens": ["<pad>", "<unk>", "<bos>"]})"),
                    Catch::Contains("'max_tokens'"));
  CHECK_THROWS_WITH(load_text("{" + head.substr(0, head.size() - 2) + "}"), Catch::Contains("'tokens'"));
  CHECK_THROWS_WITH(load_text("{" + head + "\"tokens\": [\"<pad>\", \"<bos>\", \"<unk>\"]}"),
                    Catch::Contains("'tokens'[1]") && Catch::Contains("<unk>"));
  CHECK_THROWS_WITH(load_text("{" + head + "\"tokens\": [\"<pad>\", \"<unk>\"]}"), Catch::Contains("'tokens' must start"));
  CHECK_THROWS_WITH(load_text("{" + head + "\"tokens\": [\"<pad>\", \"<unk>\", \"<bos>\", 5]}"),
                    Catch::Contains("'tokens'[3] is not a string"));
  CHECK_THROWS_WITH(load_text("{" + head + "\"tokens\": [\"<pad>\", \"<unk>\", \"<bos>\", \"Walks\"]}"),
                    Catch::Contains(file) && Catch::Contains("'tokens'") && Catch::Contains("'Walks'"));
  CHECK_THROWS_WITH(load_text("{" + head + "\"tokens\": [\"<pad>\", \"<unk>\", \"<bos>\", \"a\", \"a\"]}"),
                    Catch::Contains("'tokens'") && Catch::Contains("twice"));
  CHECK_THROWS_AS(load_text("{" + head + "\"tokens\": [\"<pad>\", \"<unk>\", \"<bos>\", \"a\", \"a\"]}"), fcm::FormatError);
  CHECK_NOTHROW(load_text("{" + head + "\"tokens\": [\"<pad>\", \"<unk>\", \"<bos>\", \"a\"]}"));
}

// ---- WordTextEncoder -------------------------------------------------------------------------------------

namespace {

const Words& train_captions() {
  static const Words c = {"a person walks forward then turns left", "someone waves their right hand",
                          "a person waves", "an old man walks", "someone's left hand waves bye bye"};
  return c;
}

fcm::text::WordTextEncoderConfig tiny_config() {
  fcm::text::WordTextEncoderConfig c;
  c.dim = 8;
  c.heads = 2;
  c.layers = 2;
  c.mlp_hidden = 16;
  c.max_len = 12;
  return c;
}

template <class T>
WordTextEncoder<T> tiny_encoder(const fcm::text::WordTextEncoderConfig& cfg = tiny_config(), std::uint64_t seed = 3) {
  WordTextEncoder<T> enc(Vocabulary::build(train_captions(), {1, 0, 10}), cfg);
  fcm::initialize<T>(enc, seed);
  // Non-trivial norms, and embeddings at unit scale so the gradients are not tiny.
  for (auto& [name, p] : fcm::named_parameters<T>(enc)) {
    fcm::Rng rng(std::hash<std::string>{}(name) % 1000);
    if (name.find("norm") != std::string::npos)
      for (Index i = 0; i < p->value.size(); ++i) p->value.data()[i] += T(0.3 * rng.normal());
    if (name == "embed.weight" || name == "pos.weight") p->value *= T(30);
  }
  return enc;
}

}  // namespace

TEST_CASE("WordTextEncoder gives B times L feature rows, L the longest caption, and zero padding", "[text]") {
  const auto enc = tiny_encoder<double>();
  const Words captions{"a person waves", "a person walks forward then turns left", "someone waves"};
  const auto out = enc.encode(captions);
  CHECK(out.pad.time == 8);
  CHECK(out.pad.lengths == std::vector<Index>{4, 8, 3});
  REQUIRE(out.features.rows() == 24);
  REQUIRE(out.features.cols() == 8);
  for (Index r = 0; r < out.features.rows(); ++r) {
    INFO("row " << r);
    if (out.pad.valid(r))
      CHECK(out.features.row(r).norm() > 0.1);
    else
      CHECK(out.features.row(r).isZero(0.0));
  }
  CHECK(enc.dim() == 8);
}

TEST_CASE("WordTextEncoder features of a caption do not depend on the rest of its batch", "[text]") {
  const auto enc = tiny_encoder<double>();
  const auto alone = enc.encode({"someone waves"});
  const auto batch = enc.encode({"a person walks forward then turns left", "someone waves", "an old man walks"});
  const Matrix<double> in_batch = batch.features.middleRows(batch.pad.time, alone.pad.length(0));
  CHECK((in_batch - alone.features).cwiseAbs().maxCoeff() < 1e-13);
}

TEST_CASE("WordTextEncoder passes the gradient checker on a padded batch of different lengths", "[text][gradcheck]") {
  // Input 0 only selects the batch: the checker's interleaved forward perturbs it, which runs a different
  // batch (other lengths) between the first forward and its backward. It has no gradient.
  const Vocabulary vocab = tiny_encoder<double>().vocabulary();
  const auto batch_a = vocab.batch({"a person walks forward then turns left", "someone waves", "an old man walks"});
  const auto batch_b = vocab.batch({"a person waves", "someone's left hand waves bye bye"});
  using Ctx = WordTextEncoder<double>::Context;
  for (const bool training : {false, true}) {
    DYNAMIC_SECTION((training ? "training (dropout and word dropout)" : "evaluation")) {
      auto cfg = tiny_config();
      cfg.dropout = 0.2;
      cfg.unk_dropout = 0.3;
      auto e = tiny_encoder<double>(cfg);
      const auto rep = fcm::testing::check_gradients(
          e, {Matrix<double>::Zero(1, 1)},
          [&](const std::vector<Matrix<double>>& in) {
            fcm::Rng rng(99);  // the same dropout masks in every call
            Ctx c;
            auto out = e.forward(in[0](0, 0) == 0.0 ? batch_a : batch_b, training ? &rng : nullptr, &c);
            return std::pair<Matrix<double>, Ctx>(std::move(out.features), std::move(c));
          },
          [&](const Ctx& c, const Matrix<double>& dy) {
            e.backward(c, dy);
            return std::vector<Matrix<double>>{Matrix<double>()};
          });
      INFO(rep);
      CHECK(rep.ok);
      CHECK(rep.checked > 1000);
    }
  }
}

TEST_CASE("WordTextEncoder trains only the embedding rows its batch uses, never pad", "[text]") {
  auto enc = tiny_encoder<double>();
  const auto& v = enc.vocabulary();
  const auto batch = v.batch({"a person waves", "someone waves their right hand"});
  WordTextEncoder<double>::Context ctx;
  const auto out = enc.forward(batch, nullptr, &ctx);
  fcm::zero_grad<double>(enc);
  enc.backward(ctx, Matrix<double>::Ones(out.features.rows(), out.features.cols()) +
                        fcm::testing::random_matrix(out.features.rows(), out.features.cols(), 5));
  std::set<Index> used;
  for (Index r = 0; r < batch.pad.rows(); ++r)
    if (batch.pad.valid(r)) used.insert(batch.ids[static_cast<size_t>(r)]);
  const auto& g = enc.embedding().weight().grad;
  for (Index id = 0; id < v.size(); ++id) {
    INFO("id " << id << " '" << v.token(id) << "'");
    if (used.count(id))
      CHECK(g.row(id).norm() > 0.0);
    else
      CHECK(g.row(id).isZero(0.0));
  }
  CHECK(g.row(Vocabulary::pad_id).isZero(0.0));
  const auto& gp = enc.positions().weight().grad;  // only the first L positions
  CHECK(gp.topRows(batch.pad.time).norm() > 0.0);
  CHECK(gp.bottomRows(gp.rows() - batch.pad.time).isZero(0.0));
}

TEST_CASE("WordTextEncoder word dropout turns only word ids into unk, only in training", "[text]") {
  auto cfg = tiny_config();
  cfg.unk_dropout = 0.5;
  cfg.dropout = 0.0;
  const auto enc = tiny_encoder<float>(cfg);
  const auto batch = enc.vocabulary().batch(Words(8, "a person walks forward then turns left"));
  WordTextEncoder<float>::Context ctx;
  fcm::Rng rng(1);
  enc.forward(batch, &rng, &ctx);
  Index replaced = 0, words = 0;
  for (size_t r = 0; r < batch.ids.size(); ++r) {
    const Index before = batch.ids[r], after = ctx.embed.ids[r];
    if (before >= Vocabulary::first_word_id) {
      ++words;
      if (after == Vocabulary::unk_id) ++replaced;
      else CHECK(after == before);
    } else {
      CHECK(after == before);  // <bos> and <pad> stay
    }
  }
  CHECK(words == 56);
  CHECK(replaced > 14);  // ~28 expected at p = 0.5
  CHECK(replaced < 42);
  enc.forward(batch, nullptr, &ctx);
  CHECK(ctx.embed.ids == batch.ids);
}

TEST_CASE("WordTextEncoder init is deterministic and float and double agree", "[text]") {
  auto a = tiny_encoder<float>();
  auto b = tiny_encoder<float>();
  const auto na = fcm::named_parameters<float>(a), nb = fcm::named_parameters<float>(b);
  REQUIRE(na.size() == nb.size());
  for (size_t i = 0; i < na.size(); ++i) CHECK(na[i].second->value == nb[i].second->value);
  CHECK(na.front().first == "embed.weight");
  CHECK(na.back().first == "norm.bias");

  WordTextEncoder<double> d(a.vocabulary(), tiny_config());
  fcm::copy_parameters<double, float>(d, a);
  const Words captions{"a person waves", "someone's left hand waves bye bye"};
  const Matrix<double> fd = a.encode(captions).features.cast<double>();
  CHECK((fd - d.encode(captions).features).cwiseAbs().maxCoeff() < 1e-4);
}

TEST_CASE("WordTextEncoder learns a left versus right probe in a few steps", "[text]") {
  // Mean-pooled features projected on a fixed direction must read +1 for "left" captions, -1 for "right":
  // end to end, the gradient the flow head would send makes the encoder separate them.
  auto cfg = tiny_config();
  cfg.dim = 16;
  cfg.dropout = 0.0;
  cfg.unk_dropout = 0.0;
  WordTextEncoder<double> enc(Vocabulary::build({"a person turns left", "a person turns right", "someone waves the left hand",
                                                 "someone waves the right hand"},
                                                {1, 0, 10}),
                              cfg);
  fcm::initialize<double>(enc, 11);
  const Words captions{"a person turns left", "a person turns right", "someone waves the left hand", "someone waves the right hand"};
  const std::vector<double> target{1, -1, 1, -1};
  Matrix<double> w = fcm::testing::random_matrix(1, cfg.dim, 2);
  w /= w.norm();
  auto step = [&](double lr) {
    WordTextEncoder<double>::Context ctx;
    const auto out = enc.forward(captions, nullptr, &ctx);
    Matrix<double> d = Matrix<double>::Zero(out.features.rows(), out.features.cols());
    double loss = 0.0;
    for (Index b = 0; b < out.pad.batch; ++b) {
      const Index len = out.pad.length(b);
      const double s = (out.features.middleRows(b * out.pad.time, len).colwise().mean() * w.transpose())(0, 0);
      const double r = s - target[static_cast<size_t>(b)];
      loss += r * r / static_cast<double>(out.pad.batch);
      for (Index t = 0; t < len; ++t) d.row(b * out.pad.time + t) = (2.0 * r / static_cast<double>(out.pad.batch * len)) * w;
    }
    fcm::zero_grad<double>(enc);
    enc.backward(ctx, d);
    fcm::for_each_parameter<double>(enc, [&](const std::string&, fcm::Parameter<double>& p) { p.value -= lr * p.grad; });
    return loss;
  };
  const double first = step(0.01);
  double last = first;
  for (int i = 0; i < 60; ++i) last = step(0.01);
  INFO("loss " << first << " -> " << last);
  CHECK(first > 0.5);
  CHECK(last < 1e-3 * first);
}

TEST_CASE("WordTextEncoder rejects bad configs and batches with clear messages", "[text]") {
  const Vocabulary v = Vocabulary::build({"a person walks"}, {1, 0, 16});
  auto cfg = tiny_config();
  cfg.max_len = 8;
  CHECK_THROWS_WITH(WordTextEncoder<float>(v, cfg), Catch::Contains("max_len 8") && Catch::Contains("max_tokens 16"));
  cfg = tiny_config();
  cfg.heads = 3;
  CHECK_THROWS_AS(WordTextEncoder<float>(v, cfg), fcm::ShapeError);
  cfg = tiny_config();
  cfg.unk_dropout = 1.0;
  CHECK_THROWS_WITH(WordTextEncoder<float>(Vocabulary::build({"a"}, {1, 0, 8}), cfg), Catch::Contains("unk_dropout"));

  const auto enc = tiny_encoder<float>();
  using fcm::text::TokenBatch;
  CHECK_THROWS_WITH(enc.forward(TokenBatch{{2, 3, 0}, Padding(3, {3, 0})}), Catch::Contains("ids"));
  CHECK_THROWS_WITH(enc.forward(TokenBatch{{2, 3, 0, 0}, Padding(2, {2, 0})}), Catch::Contains("caption 1 has no token"));
  CHECK_THROWS_WITH(enc.forward(TokenBatch{std::vector<Index>(13, 2), Padding(13, {13})}), Catch::Contains("max_len 12"));
  CHECK_THROWS_WITH(enc.forward(TokenBatch{{2, 999}, Padding(2, {2})}), Catch::Contains("999"));
  CHECK_THROWS_AS(enc.forward(TokenBatch{{}, Padding(0, {})}), fcm::ShapeError);

  auto e2 = tiny_encoder<float>();
  WordTextEncoder<float>::Context ctx;
  e2.forward(Words{"a person"}, nullptr, &ctx);
  CHECK_THROWS_WITH(e2.backward(ctx, Matrix<float>::Zero(2, 8)), Catch::Contains("dfeatures"));
}

// ---- PrecomputedFeatures ---------------------------------------------------------------------------------

namespace {

struct Store {
  Words captions{"a person walks", "someone waves their right hand", "A person walks."};
  std::vector<Matrix<double>> features{fcm::testing::random_matrix(3, 4, 1), fcm::testing::random_matrix(6, 4, 2),
                                       fcm::testing::random_matrix(1, 4, 3)};
};

void write_text(const std::filesystem::path& p, const std::string& text) { std::ofstream(p, std::ios::binary) << text; }

}  // namespace

TEST_CASE("PrecomputedFeatures reads back a written store and pads a batch of different lengths", "[text][io]") {
  fcm::test::TempDir dir("fcm-text");
  const Store s;
  fcm::text::write_precomputed_features(dir.path, s.captions, s.features);
  CHECK(dir.entry_count() == 4);  // three feature files and index.json, no temporary left

  const PrecomputedFeatures<double> store(dir.path, 4);
  CHECK(store.size() == 3);
  CHECK(store.dim() == 4);
  CHECK(store.contains("A person walks."));
  CHECK_FALSE(store.contains("a person walks."));  // keys are exact
  for (size_t i = 0; i < s.captions.size(); ++i)  // stored as float32
    CHECK((store.features_of(s.captions[i]) - s.features[i].cast<float>().cast<double>()).cwiseAbs().maxCoeff() == 0.0);

  const auto out = store.encode({"someone waves their right hand", "A person walks.", "a person walks"});
  CHECK(out.pad.time == 6);
  CHECK(out.pad.lengths == std::vector<Index>{6, 1, 3});
  REQUIRE(out.features.rows() == 18);
  REQUIRE(out.features.cols() == 4);
  CHECK(out.features.middleRows(0, 6) == store.features_of("someone waves their right hand"));
  CHECK(out.features.middleRows(6, 1) == store.features_of("A person walks."));
  CHECK(out.features.middleRows(12, 3) == store.features_of("a person walks"));
  CHECK(out.features.middleRows(7, 5).isZero(0.0));
  CHECK(out.features.middleRows(15, 3).isZero(0.0));

  // The training interface: forward is encode, backward leaves nothing to update.
  PrecomputedFeatures<float> f(dir.path);
  fcm::Rng rng(1);
  PrecomputedFeatures<float>::Context ctx;
  const auto fo = f.forward({"a person walks"}, &rng, &ctx);
  CHECK(fo.features == f.encode({"a person walks"}).features);
  f.backward(ctx, fo.features);
  CHECK(fcm::parameter_count<float>(f) == 0);
}

TEST_CASE("PrecomputedFeatures names the caption and the store for a caption it does not hold", "[text]") {
  fcm::test::TempDir dir("fcm-text");
  const Store s;
  fcm::text::write_precomputed_features(dir.path, s.captions, s.features);
  const PrecomputedFeatures<float> store(dir.path);
  CHECK_THROWS_AS(store.encode({"a person walks", "a person flies"}), std::out_of_range);
  CHECK_THROWS_WITH(store.encode({"a person walks", "a person flies"}),
                    Catch::Contains("'a person flies'") && Catch::Contains(dir.path.string()));
  CHECK_THROWS_AS(store.encode({}), fcm::ShapeError);
}

TEST_CASE("PrecomputedFeatures checks the feature width against the index and the expected width", "[text][io]") {
  fcm::test::TempDir dir("fcm-text");
  const Store s;
  fcm::text::write_precomputed_features(dir.path, s.captions, s.features);
  CHECK_THROWS_AS(PrecomputedFeatures<float>(dir.path, 768), fcm::ShapeError);
  CHECK_THROWS_WITH(PrecomputedFeatures<float>(dir.path, 768), Catch::Contains("4-d") && Catch::Contains("768-d"));

  fcm::save_npy(dir / "000001.npy", fcm::testing::random_matrix(6, 5, 9));  // one file 5 wide
  CHECK_THROWS_AS(PrecomputedFeatures<float>(dir.path), fcm::FormatError);
  CHECK_THROWS_WITH(PrecomputedFeatures<float>(dir.path),
                    Catch::Contains("000001.npy") && Catch::Contains("[6, 5]") && Catch::Contains("someone waves"));
  const Matrix<double> flat = fcm::testing::random_matrix(1, 4, 9);
  fcm::save_npy(dir / "000001.npy", flat, {4});  // 1-d
  CHECK_THROWS_WITH(PrecomputedFeatures<float>(dir.path), Catch::Contains("000001.npy") && Catch::Contains("expected [tokens, 4]"));

  CHECK_THROWS_AS(fcm::text::write_precomputed_features(dir / "bad", Words{"a", "b"},
                                                        std::vector<Matrix<double>>{Matrix<double>::Zero(2, 4), Matrix<double>::Zero(2, 3)}),
                  fcm::ShapeError);
  CHECK_THROWS_WITH(fcm::text::write_precomputed_features(dir / "bad", Words{"a", "a"},
                                                          std::vector<Matrix<double>>{Matrix<double>::Zero(2, 4), Matrix<double>::Zero(2, 4)}),
                    Catch::Contains("twice"));
  CHECK_THROWS_AS(fcm::text::write_precomputed_features(dir / "bad", Words{"a"}, std::vector<Matrix<double>>{Matrix<double>::Zero(0, 4)}),
                  fcm::ShapeError);
}

TEST_CASE("PrecomputedFeatures honours a length field for files saved at a padded length", "[text][io]") {
  fcm::test::TempDir dir("fcm-text");
  const Matrix<double> padded = fcm::testing::random_matrix(5, 3, 4);
  fcm::save_npy(dir / "x.npy", padded);  // float64 files are read too
  auto index = [&](const std::string& entry) {
    write_text(dir / "index.json", R"({"format": "fcm-text-features", "version": 1, "dim": 3, "entries": [)" + entry + "]}");
  };
  index(R"({"caption": "a person walks", "file": "x.npy", "length": 2})");
  const PrecomputedFeatures<double> store(dir.path);
  CHECK(store.features_of("a person walks") == padded.topRows(2));
  CHECK(store.encode({"a person walks"}).pad.lengths == std::vector<Index>{2});
  for (const char* bad : {"0", "6", "1.5", "\"2\""}) {
    index(std::string(R"({"caption": "a person walks", "file": "x.npy", "length": )") + bad + "}");
    CHECK_THROWS_WITH(PrecomputedFeatures<double>(dir.path), Catch::Contains("'entries[0].length'"));
  }
}

TEST_CASE("PrecomputedFeatures rejects a malformed index naming the file and field", "[text][io]") {
  fcm::test::TempDir dir("fcm-text");
  fcm::save_npy(dir / "x.npy", fcm::testing::random_matrix(2, 3, 4));
  const std::string index_file = (dir / "index.json").string();
  auto open_with = [&](const std::string& text) {
    write_text(dir / "index.json", text);
    return PrecomputedFeatures<float>(dir.path);
  };
  const std::string head = R"("format": "fcm-text-features", "version": 1, "dim": 3, )";
  CHECK_THROWS_AS(PrecomputedFeatures<float>(dir / "nowhere"), fcm::IoError);
  CHECK_THROWS_WITH(open_with("{"), Catch::Contains(index_file) && Catch::Contains("not valid JSON"));
  CHECK_THROWS_WITH(open_with(R"({"format": "x", "version": 1, "dim": 3, "entries": []})"), Catch::Contains("'format'"));
  CHECK_THROWS_WITH(open_with(R"({"format": "fcm-text-features", "version": 1, "dim": 0, "entries": []})"), Catch::Contains("'dim'"));
  CHECK_THROWS_WITH(open_with("{" + head + R"("entries": {}})"), Catch::Contains("'entries'"));
  CHECK_THROWS_WITH(open_with("{" + head + R"("entries": [], "more": 1})"), Catch::Contains("unknown field 'more'"));
  CHECK_THROWS_WITH(open_with("{" + head + R"("entries": [{"file": "x.npy"}]})"), Catch::Contains("'entries[0].caption'"));
  CHECK_THROWS_WITH(open_with("{" + head + R"("entries": [{"caption": "a", "file": "x.npy", "mask": 1}]})"),
                    Catch::Contains("'entries[0].mask'"));
  CHECK_THROWS_WITH(open_with("{" + head + R"("entries": [{"caption": "a", "file": "x.npy"}, {"caption": "a", "file": "x.npy"}]})"),
                    Catch::Contains("'entries[1].caption'") && Catch::Contains("repeats"));
  CHECK_THROWS_WITH(open_with("{" + head + R"("entries": [{"caption": "a", "file": "../x.npy"}]})"), Catch::Contains("'..'"));
  CHECK_THROWS_WITH(open_with("{" + head + R"("entries": [{"caption": "a", "file": "/etc/x.npy"}]})"),
                    Catch::Contains("'entries[0].file'"));
  CHECK_THROWS_AS(open_with("{" + head + R"("entries": [{"caption": "a", "file": "missing.npy"}]})"), fcm::IoError);
  CHECK_THROWS_WITH(open_with("{" + head + R"("entries": [{"caption": "a", "file": "missing.npy"}]})"), Catch::Contains("missing.npy"));
  write_text(dir / "junk.npy", "not an npy file at all");
  CHECK_THROWS_AS(open_with("{" + head + R"("entries": [{"caption": "a", "file": "junk.npy"}]})"), fcm::FormatError);
  CHECK(open_with("{" + head + R"("entries": [{"caption": "a", "file": "x.npy"}]})").size() == 1);
  CHECK(open_with("{" + head + R"("entries": []})").size() == 0);
}
