// The T2M evaluator's encoders (include/fcm/eval/t2m_evaluator.hpp): gradient checks in double, the text
// input's token rules, the motion input's normalisation and padding, and the directory round trip.
#include <fcm/core.hpp>
#include <fcm/eval/t2m_evaluator.hpp>
#include <fcm/testing/gradcheck.hpp>

#include "parity/fixture.hpp"
#include "support/temp_dir.hpp"

#include <nlohmann/json.hpp>

#include <catch2/catch.hpp>

#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <string>
#include <utility>
#include <vector>

using fcm::Index;
using fcm::Matrix;
using fcm::Padding;
using fcm::Rng;
using fcm::data::Token;
using fcm::eval::T2MEvaluator;
using fcm::eval::T2MEvaluatorConfig;
using fcm::testing::check_gradients;
using fcm::testing::random_matrix;
using Catch::Matchers::Contains;

namespace {

// Zero biases (the original's init) put the LeakyReLU kink exactly under zero-padded frames, where finite
// differences are meaningless; random biases move every pre-activation off it.
template <class M>
void randomize_biases(M& module, std::uint64_t seed) {
  Rng rng(seed);
  fcm::for_each_parameter<double>(module, [&](const std::string& name, fcm::Parameter<double>& p) {
    if (name.size() >= 4 && name.compare(name.size() - 4, 4, "bias") == 0)
      for (Index i = 0; i < p.value.size(); ++i) p.value.data()[i] = 0.3 * rng.normal();
  });
}

T2MEvaluatorConfig small_config() {
  T2MEvaluatorConfig c;
  c.dim_pose = 9;  // 5 motion features + 4 contacts
  c.movement_hidden = 6;
  c.movement_latent = 5;
  c.motion_hidden = 4;
  c.text_hidden = 3;
  c.coemb = 4;
  c.word_dim = 5;
  c.max_text_len = 4;
  c.max_motion_length = 12;
  return c;
}

fcm::eval::EvaluatorVocabulary small_vocabulary() {
  return fcm::eval::EvaluatorVocabulary({"unk", "sos", "eos", "a", "person", "walk", "left", "slowly", "wave", "hand"});
}

T2MEvaluator<double> small_evaluator(std::uint64_t seed) {
  const T2MEvaluatorConfig c = small_config();
  fcm::RowVector<double> mean(c.dim_pose), stddev(c.dim_pose);
  for (Index d = 0; d < c.dim_pose; ++d) {
    mean(d) = 0.1 * static_cast<double>(d) - 0.3;
    stddev(d) = 0.5 + 0.05 * static_cast<double>(d);
  }
  T2MEvaluator<double> e(c, small_vocabulary(), mean, stddev);
  fcm::initialize<double>(e, seed);
  randomize_biases(e, seed + 1);
  return e;
}

std::vector<Token> tokens(std::initializer_list<const char*> words) {
  std::vector<Token> out;
  for (const char* w : words) {
    std::string s(w);
    const auto slash = s.find('/');
    out.push_back({s.substr(0, slash), s.substr(slash + 1)});
  }
  return out;
}

}  // namespace

TEST_CASE("T2M movement encoder passes the gradient checker, in evaluation and with dropout", "[eval][evaluator][gradcheck]") {
  for (bool training : {false, true}) {
    fcm::eval::MovementConvEncoder<double> enc(5, 6, 4, 0.2, 0.2);
    fcm::initialize<double>(enc, 11);
    randomize_biases(enc, 12);
    enc.train(training);
    const Index B = 2, T = 12;
    Matrix<double> x = random_matrix(B * T, 5, 3);
    x.bottomRows(4).setZero();  // the second sample has 8 frames, then the original's zero padding
    CHECK(enc.output_length(T) == 3);
    using Ctx = fcm::eval::MovementConvEncoder<double>::Context;
    auto rep = check_gradients(
        enc, {x},
        [&](const std::vector<Matrix<double>>& in) {
          Rng rng(5);  // the same dropout masks at every evaluation
          Ctx c;
          Matrix<double> y = enc.forward(in[0], B, T, rng, &c);
          return std::pair{y, c};
        },
        [&](const Ctx& c, const Matrix<double>& d) { return std::vector<Matrix<double>>{enc.backward(c, d)}; });
    INFO("training " << training << "\n" << rep);
    CHECK(rep.ok);
  }
}

TEST_CASE("T2M co-embedding encoders pass the gradient checker over ragged lengths", "[eval][evaluator][gradcheck]") {
  SECTION("motion encoder: Linear, BiGRU with learned h0, output net") {
    fcm::eval::BiGruCoEncoder<double> enc(5, 4, 3, 0.2);
    fcm::initialize<double>(enc, 12);
    const Padding pad(4, {4, 1, 3});
    using Ctx = fcm::eval::BiGruCoEncoder<double>::Context;
    auto rep = check_gradients(
        enc, {random_matrix(12, 5, 4)},
        [&](const std::vector<Matrix<double>>& in) {
          Ctx c;
          Matrix<double> y = enc.forward(in[0], pad, &c);
          return std::pair{y, c};
        },
        [&](const Ctx& c, const Matrix<double>& d) { return std::vector<Matrix<double>>{enc.backward(c, d)}; });
    INFO(rep);
    CHECK(rep.ok);
  }
  SECTION("text encoder: word vectors plus POS projection") {
    fcm::eval::T2MTextEncoder<double> enc(5, 15, 3, 4, 0.2);
    fcm::initialize<double>(enc, 13);
    const Padding pad(5, {5, 2, 4});
    Matrix<double> pos = Matrix<double>::Zero(15, 15);
    for (Index i = 0; i < 15; ++i) pos(i, (i * 7) % 15) = 1.0;
    using Ctx = fcm::eval::T2MTextEncoder<double>::Context;
    auto rep = check_gradients(
        enc, {random_matrix(15, 5, 6)},
        [&](const std::vector<Matrix<double>>& in) {
          Ctx c;
          Matrix<double> y = enc.forward(in[0], pos, pad, &c);
          return std::pair{y, c};
        },
        [&](const Ctx& c, const Matrix<double>& d) { return std::vector<Matrix<double>>{enc.backward(c, d)}; });
    INFO(rep);
    CHECK(rep.ok);
  }
}

TEST_CASE("T2M evaluator: whole motion and text paths pass the gradient checker", "[eval][evaluator][gradcheck]") {
  T2MEvaluator<double> e = small_evaluator(21);
  SECTION("motion path, input and every movement and motion parameter") {
    std::vector<Matrix<double>> raw = {random_matrix(12, 9, 1), random_matrix(9, 9, 2), random_matrix(5, 9, 3)};
    const fcm::eval::EvaluatorMotionBatch<double> mb = e.motion_batch(raw);
    CHECK(mb.lengths == std::vector<Index>{12, 8, 4});
    using Ctx = T2MEvaluator<double>::MotionContext;
    auto rep = check_gradients(
        e, {mb.x},
        [&](const std::vector<Matrix<double>>& in) {
          fcm::eval::EvaluatorMotionBatch<double> b = mb;
          b.x = in[0];
          Rng rng(1);
          Ctx c;
          Matrix<double> y = e.encode_motion(b, rng, &c);
          return std::pair{y, c};
        },
        [&](const Ctx& c, const Matrix<double>& d) { return std::vector<Matrix<double>>{e.backward_motion(c, d)}; });
    INFO(rep);
    CHECK(rep.ok);
  }
  SECTION("text path, with learned word vectors") {
    const auto tb = e.text_batch({tokens({"a/DET", "person/NOUN", "walk/VERB", "left/ADV"}),
                                  tokens({"wave/VERB", "hand/NOUN"}), tokens({"zzz/NOUN"})});
    using Ctx = T2MEvaluator<double>::TextContext;
    auto rep = check_gradients(
        e, {},
        [&](const std::vector<Matrix<double>>&) {
          Ctx c;
          Matrix<double> y = e.encode_text(tb, &c);
          return std::pair{y, c};
        },
        [&](const Ctx& c, const Matrix<double>& d) {
          e.backward_text(c, d);
          return std::vector<Matrix<double>>{};
        });
    INFO(rep);
    CHECK(rep.ok);
  }
}

TEST_CASE("T2M evaluator text input follows the original's token rules", "[eval][evaluator]") {
  T2MEvaluator<double> e = small_evaluator(3);
  const auto& v = e.vocabulary();
  // 6 tokens, max_text_len 4: cropped to 4, then sos/eos; unknown 'zzz' -> unk with OTHER; VIP overrides.
  const auto tb = e.text_batch({tokens({"a/DET", "zzz/VERB", "left/ADV", "slowly/ADV", "walk/VERB", "hand/NOUN"}),
                                tokens({"person/NOUN"})});
  const Index L = 6;
  REQUIRE(tb.pad.time == L);
  CHECK(tb.pad.lengths == std::vector<Index>{6, 3});
  auto cls = [&](Index row) {
    Index k = -1;
    for (Index j = 0; j < 15; ++j)
      if (tb.pos_onehot(row, j) == 1.0) k = j;
    CHECK(tb.pos_onehot.row(row).sum() == 1.0);
    return k;
  };
  CHECK(tb.word_rows[0] == v.find("sos"));
  CHECK(cls(0) == fcm::eval::kEvaluatorPosOther);
  CHECK(tb.word_rows[1] == v.find("a"));
  CHECK(cls(1) == 2);  // DET
  CHECK(tb.word_rows[2] == v.unk());
  CHECK(cls(2) == fcm::eval::kEvaluatorPosOther);  // unknown word: OTHER whatever its tag
  CHECK(cls(3) == 9);   // left: Loc_VIP over ADV
  CHECK(cls(4) == 13);  // slowly: Desc_VIP
  CHECK(tb.word_rows[5] == v.find("eos"));
  CHECK(tb.word_rows[L + 1] == v.find("person"));
  CHECK(cls(L + 1) == 1);  // NOUN
  CHECK(tb.word_rows[L + 2] == v.find("eos"));
  CHECK(tb.word_rows[L + 3] == v.unk());  // padding
  CHECK(fcm::eval::evaluator_pos_class("walk", "NOUN") == 12);  // Act_VIP
  CHECK(fcm::eval::evaluator_pos_class("foot", "VERB") == 10);  // Body_VIP
  CHECK(fcm::eval::evaluator_pos_class("chair", "NOUN") == 11); // Obj_VIP
  CHECK(fcm::eval::evaluator_pos_class("the", "PUNCT") == fcm::eval::kEvaluatorPosOther);
}

TEST_CASE("T2M evaluator motion input: normalised, contacts dropped, cut to the unit, zero padded to 196", "[eval][evaluator]") {
  T2MEvaluator<double> e = small_evaluator(4);
  const Matrix<double> a = random_matrix(14, 9, 7);
  const auto mb = e.motion_batch(std::vector<Matrix<double>>{a});
  CHECK(mb.time == 12);  // max_motion_length (12 here) >= the longest cut length
  CHECK(mb.lengths == std::vector<Index>{12});
  CHECK(mb.x.cols() == 5);
  for (Index t = 0; t < 12; ++t)
    for (Index j = 0; j < 5; ++j) CHECK(mb.x(t, j) == Approx((a(t, j) - e.mean()(j)) / e.stddev()(j)).epsilon(1e-14));
  // a batch's embedding of a motion does not depend on what else is in the batch
  const Matrix<double> b = random_matrix(6, 9, 8);
  Rng r(0);
  const Matrix<double> alone = e.encode_motion(e.motion_batch(std::vector<Matrix<double>>{b}), r);
  const Matrix<double> together = e.encode_motion(e.motion_batch(std::vector<Matrix<double>>{a, b}), r);
  CHECK((alone.row(0) - together.row(1)).cwiseAbs().maxCoeff() < 1e-12);
  CHECK_THROWS_WITH(e.motion_batch(std::vector<Matrix<double>>{random_matrix(3, 9, 9)}), Contains("fewer than unit_length 4"));
  CHECK_THROWS_WITH(e.motion_batch(std::vector<Matrix<double>>{random_matrix(8, 7, 9)}), Contains("expected 9"));
}

TEST_CASE("T2M evaluator directory round trip and its errors", "[eval][evaluator][io]") {
  fcm::test::TempDir tmp("fcm-evaluator");
  T2MEvaluator<float> e(small_config(), small_vocabulary(), fcm::RowVector<double>::Zero(9), fcm::RowVector<double>::Ones(9));
  fcm::initialize<float>(e, 5);
  e.save(tmp.path / "ev");
  T2MEvaluator<float> back = T2MEvaluator<float>::load(tmp.path / "ev");
  const std::vector<std::vector<Token>> caps = {tokens({"a/DET", "person/NOUN", "walk/VERB"})};
  CHECK((e.encode_text(caps) - back.encode_text(caps)).cwiseAbs().maxCoeff() == 0.0f);
  const std::vector<Matrix<float>> mo = {random_matrix(8, 9, 1).cast<float>()};
  CHECK((e.encode_motion(mo) - back.encode_motion(mo)).cwiseAbs().maxCoeff() == 0.0f);
  CHECK(back.config().coemb == 4);

  {
    std::ofstream(tmp.path / "ev" / "evaluator.json") << R"({"format": "fcm-t2m-evaluator-1", "coemb": 4, "hiden": 3})";
  }
  CHECK_THROWS_WITH(T2MEvaluator<float>::load(tmp.path / "ev"), Contains("unknown field 'hiden'"));
  {
    std::ofstream(tmp.path / "ev" / "evaluator.json") << R"({"format": "something-else"})";
  }
  CHECK_THROWS_WITH(T2MEvaluator<float>::load(tmp.path / "ev"), Contains("field 'format'"));
  CHECK_THROWS_WITH(fcm::eval::EvaluatorVocabulary({"a", "sos", "eos"}), Contains("'unk' is missing"));
  CHECK_THROWS_WITH(fcm::eval::EvaluatorVocabulary({"unk", "sos", "eos", "sos"}), Contains("line 4: 'sos' appears twice"));
  CHECK_THROWS_WITH(T2MEvaluator<float>::load(tmp.path / "missing"), Contains("not a directory"));
}

// tests/parity/gen_t2m_evaluator.py: a checkpoint of the published finest.tar layout with random weights and
// a random GloVe subset, converted by scripts/convert-t2m-evaluator.py; embeddings and gradients from the
// torch reference of the original modules (tests/parity/t2m_reference.py), in float64, at T = 24 frames.
TEST_CASE("T2M evaluator loaded from a converted torch checkpoint matches torch", "[parity][evaluator]") {
  const fcm::parity::Fixture fx("t2m_evaluator_small");
  const std::filesystem::path fixtures(FCM_TEST_FIXTURES_DIR);
  nlohmann::json meta;
  std::ifstream(fixtures / "t2m_evaluator_small" / "meta.json") >> meta;
  const std::filesystem::path model_dir = fixtures / "t2m_evaluator_small" / meta["model_dir"].get<std::string>();
  std::vector<std::vector<Token>> captions;
  for (const auto& c : meta["captions"]) {
    std::vector<Token> t;
    for (const auto& w : c) {
      const std::string s = w.get<std::string>();
      t.push_back({s.substr(0, s.find('/')), s.substr(s.find('/') + 1)});
    }
    captions.push_back(std::move(t));
  }
  const Index B = meta["batch"].get<Index>(), T = 24, D = 263;
  const Matrix<double> raw = fx.matrix("motion_raw");  // [B*T, 263] (the fixture reader flattens leading axes)
  REQUIRE(raw.rows() == B * T);
  const std::vector<Index> lengths = fx.integers("lengths");

  auto run = [&](auto tag, double tol) {
    using S = decltype(tag);
    T2MEvaluator<S> e = T2MEvaluator<S>::load(model_dir);
    CHECK(e.vocabulary().size() == 40);
    std::vector<Matrix<S>> clips;
    for (Index b = 0; b < B; ++b) clips.push_back(raw.middleRows(b * T, lengths[static_cast<size_t>(b)]).cast<S>());

    // motion: lengths cut to multiples of 4 as Text2MotionDatasetV2 does, padded to the fixture's T
    const auto mb = e.motion_batch(clips, T);
    CHECK(mb.lengths == fx.integers("lengths_cut"));
    typename T2MEvaluator<S>::MotionContext mc;
    Rng unused(0);
    const Matrix<S> me = e.encode_motion(mb, unused, &mc);
    fcm::parity::Fixture::check_close("motion embedding", me.template cast<double>(), fx.matrix("motion_emb_cut"), tol);
    fcm::zero_grad<S>(e);
    const Matrix<S> dx = e.backward_motion(mc, fx.matrix("dmotion_emb").cast<S>());
    // the fixture's gradient is by the normalised input [B*T, 263]; the evaluator reads the first 259
    const Matrix<double> want_dx = fx.matrix("dmotion_normalised_cut");
    fcm::parity::Fixture::check_close("d normalised motion", dx.template cast<double>(), want_dx.leftCols(D - 4), tol);
    CHECK(want_dx.rightCols(4).cwiseAbs().maxCoeff() == 0.0);

    // text
    typename T2MEvaluator<S>::TextContext tc;
    const auto tb = e.text_batch(captions);
    CHECK(tb.pad.lengths == fx.integers("cap_lens"));
    const Matrix<S> te = e.encode_text(tb, &tc);
    fcm::parity::Fixture::check_close("text embedding", te.template cast<double>(), fx.matrix("text_emb"), tol);
    e.word_vectors().trainable = false;  // GloVe vectors are fixed in the original
    e.backward_text(tc, fx.matrix("dtext_emb").cast<S>());

    for (auto& [name, p] : fcm::named_parameters<S>(e)) {
      if (name == "word_vectors") continue;
      const bool text = name.rfind("text_encoder.", 0) == 0;
      const std::string key = (text ? "grad." : "grad_cut.") + name;
      INFO(key);
      REQUIRE(fx.has(key));
      fcm::parity::Fixture::check_close(key, p->grad.template cast<double>(), fx.parameter(key), tol);
    }
  };
  SECTION("double") { run(double{}, 1e-10); }
  SECTION("float") { run(float{}, 2e-4); }
}

// Hidden: run by ctest's parity_t2m_full_size (tests/parity/run_t2m_full_size.py), which writes a full-size
// (published dimensions, ~21.7 M parameters) random checkpoint of the finest.tar layout, converts it, and
// points FCM_T2M_FULL_SIZE_DIR at the result; 87 MB, so generated at test time and never committed.
TEST_CASE("T2M evaluator at the published size: converted checkpoint matches torch", "[.t2m-full-size]") {
  const char* env = std::getenv("FCM_T2M_FULL_SIZE_DIR");
  REQUIRE(env != nullptr);
  const std::filesystem::path dir(env);
  nlohmann::json want;
  std::ifstream(dir / "expected.json") >> want;
  T2MEvaluator<float> e = T2MEvaluator<float>::load(dir / want["model_dir"].get<std::string>());
  CHECK(e.config().motion_hidden == 1024);
  CHECK(e.config().coemb == 512);
  CHECK(fcm::parameter_count<float>(e) > 21'000'000);
  const fcm::NpyArray<double> raw = fcm::load_npy<double>(dir / want["motions"].get<std::string>());
  REQUIRE(raw.shape.size() == 3);
  const Index T = raw.shape[1], D = raw.shape[2];
  std::vector<Matrix<float>> clips;
  std::vector<std::vector<Token>> captions;
  for (size_t b = 0; b < want["lengths"].size(); ++b) {
    const Index len = want["lengths"][b].get<Index>();
    Matrix<float> m(len, D);
    for (Index t = 0; t < len; ++t)
      for (Index d = 0; d < D; ++d) m(t, d) = static_cast<float>(raw.data[static_cast<size_t>((static_cast<Index>(b) * T + t) * D + d)]);
    clips.push_back(std::move(m));
    std::vector<Token> toks;
    for (const auto& w : want["captions"][b]) {
      const std::string s = w.get<std::string>();
      toks.push_back({s.substr(0, s.find('/')), s.substr(s.find('/') + 1)});
    }
    captions.push_back(std::move(toks));
  }
  auto as_matrix = [](const nlohmann::json& rows) {
    Matrix<double> m(static_cast<Index>(rows.size()), static_cast<Index>(rows[0].size()));
    for (Index i = 0; i < m.rows(); ++i)
      for (Index j = 0; j < m.cols(); ++j) m(i, j) = rows[static_cast<size_t>(i)][static_cast<size_t>(j)].get<double>();
    return m;
  };
  const Matrix<float> me = e.encode_motion(clips), te = e.encode_text(captions);
  CHECK(me.cols() == 512);
  fcm::parity::Fixture::check_close("motion embedding", me.cast<double>(), as_matrix(want["motion_embeddings"]), 1e-4);
  fcm::parity::Fixture::check_close("text embedding", te.cast<double>(), as_matrix(want["text_embeddings"]), 1e-4);
}
