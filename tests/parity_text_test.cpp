// PyTorch parity of the learned text encoder (tests/parity/gen_text.py): the tokenizer and vocabulary give the
// ids the Python reference gives, and WordTextEncoder's features and every parameter gradient match torch.
#include <fcm/core.hpp>
#include <fcm/text/word_encoder.hpp>

#include <nlohmann/json.hpp>

#include "parity/fixture.hpp"

#include <filesystem>

using fcm::Index;
using fcm::Matrix;
using fcm::parity::Fixture;

namespace {

nlohmann::json fixture_meta(const std::string& case_name) {
  const auto path = std::filesystem::path(FCM_TEST_FIXTURES_DIR) / case_name / "meta.json";
  return nlohmann::json::parse(fcm::read_file_bytes(path));
}

fcm::text::Vocabulary fixture_vocabulary(const nlohmann::json& meta) {
  return fcm::text::Vocabulary::build(meta["captions"].get<std::vector<std::string>>(),
                                      {meta["min_count"].get<Index>(), 0, meta["max_tokens"].get<Index>()});
}

fcm::text::WordTextEncoderConfig fixture_config(const nlohmann::json& meta) {
  fcm::text::WordTextEncoderConfig c;
  c.dim = meta["dim"].get<Index>();
  c.heads = meta["heads"].get<Index>();
  c.mlp_hidden = meta["mlp_hidden"].get<Index>();
  c.layers = meta["layers"].get<Index>();
  c.max_len = meta["max_len"].get<Index>();
  c.dropout = 0.1;  // inactive without an Rng, as in the eval-mode fixture
  return c;
}

}  // namespace

TEST_CASE("Vocabulary and batching give the ids of the Python reference tokenizer", "[parity][text]") {
  const Fixture fx("text_word_encoder");
  const auto meta = fixture_meta("text_word_encoder");
  const auto vocab = fixture_vocabulary(meta);
  CHECK(vocab.tokens() == meta["vocab"].get<std::vector<std::string>>());

  const auto batch = vocab.batch(meta["captions"].get<std::vector<std::string>>());
  CHECK(batch.ids == fx.integers("ids"));
  CHECK(batch.pad.lengths == fx.integers("lengths"));
  CHECK(batch.pad.time == fx.shape("ids")[1]);
}

TEST_CASE("WordTextEncoder matches torch (features and every parameter gradient)", "[parity][text]") {
  const Fixture fx("text_word_encoder");
  const auto meta = fixture_meta("text_word_encoder");
  const auto ids = fx.integers("ids");
  const auto lengths = fx.integers("lengths");
  const Index time = fx.shape("ids")[1];
  auto run = [&](auto tag, double tol) {
    using T = decltype(tag);
    fcm::text::WordTextEncoder<T> enc(fixture_vocabulary(meta), fixture_config(meta));
    fx.load_parameters<T>(enc);
    typename fcm::text::WordTextEncoder<T>::Context ctx;
    const auto out = enc.forward(fcm::text::TokenBatch{ids, fcm::Padding(time, lengths)}, nullptr, &ctx);
    Fixture::check_close("text_word_encoder y", out.features.template cast<double>(), fx.matrix("y"), tol);
    enc.backward(ctx, fx.matrix("dy").cast<T>());
    fx.check_parameter_grads<T>(enc, tol);
  };
  SECTION("double") { run(double{}, 1e-10); }
  SECTION("float") { run(float{}, 5e-5); }
}

TEST_CASE("WordTextEncoder on the fixture's captions equals the encoder on its ids", "[parity][text]") {
  const Fixture fx("text_word_encoder");
  const auto meta = fixture_meta("text_word_encoder");
  fcm::text::WordTextEncoder<double> enc(fixture_vocabulary(meta), fixture_config(meta));
  fx.load_parameters<double>(enc);
  const auto out = enc.encode(meta["captions"].get<std::vector<std::string>>());
  Fixture::check_close("text_word_encoder y from captions", out.features, fx.matrix("y"), 1e-10);
}
