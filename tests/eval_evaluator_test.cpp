// The T2M evaluator's encoders (include/fcm/eval/t2m_evaluator.hpp): gradient checks in double, the text
// input's token rules, the motion input's normalisation and padding, and the directory round trip.
#include <fcm/core.hpp>
#include <fcm/eval/t2m_evaluator.hpp>
#include <fcm/train/evaluator.hpp>
#include <fcm/testing/gradcheck.hpp>

#include "parity/fixture.hpp"
#include "support/temp_dir.hpp"

#include <nlohmann/json.hpp>

#include <catch2/catch.hpp>

#include <cstdlib>
#include <cmath>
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

// ---- training (include/fcm/train/evaluator.hpp) ------------------------------------------------------------

TEST_CASE("Contrastive loss: the original's value and gradients checked by finite differences", "[eval][evaluator][gradcheck]") {
  const Matrix<double> t = random_matrix(5, 4, 31, 2.0), m = random_matrix(5, 4, 32, 2.0);
  for (double margin : {10.0, 3.0}) {  // 3: some negatives are beyond the margin and contribute nothing
    const auto r = fcm::train::contrastive_loss(t, m, 2, margin);
    double pos = 0, neg = 0;
    for (Index b = 0; b < 5; ++b) {
      const double dp = ((t.row(b) - m.row(b)).array() + 1e-6).matrix().norm();
      const double dn = ((t.row(b) - m.row((b + 2) % 5)).array() + 1e-6).matrix().norm();
      pos += dp * dp / 5;
      neg += std::pow(std::max(margin - dn, 0.0), 2) / 5;
    }
    CHECK(r.pos == Approx(pos).epsilon(1e-13));
    CHECK(r.neg == Approx(neg).epsilon(1e-13));
    CHECK(r.loss == Approx(pos + neg).epsilon(1e-13));
    const double h = 1e-6;
    for (int which = 0; which < 2; ++which)
      for (Index i = 0; i < 20; ++i) {
        Matrix<double> tp = t, tm = t, mp = m, mm = m;
        (which == 0 ? tp : mp).data()[i] += h;
        (which == 0 ? tm : mm).data()[i] -= h;
        const double num = (fcm::train::contrastive_loss(tp, mp, 2, margin).loss -
                            fcm::train::contrastive_loss(tm, mm, 2, margin).loss) / (2 * h);
        const double ana = (which == 0 ? r.d_text : r.d_motion).data()[i];
        CHECK(ana == Approx(num).margin(1e-7));
      }
  }
  CHECK_THROWS_WITH(fcm::train::contrastive_loss(t, m, 0, 10.0), Contains("shift must be in [1, B-1]"));
}

namespace {

// A HumanML3D-format folder of `n` clips in two kinds: "walk" clips are +1 in every feature, "wave" clips -1
// (plus noise), each with its own caption, so a trained evaluator can tell them apart.
void write_two_kind_dataset(const std::filesystem::path& root, int n) {
  namespace fs = std::filesystem;
  fs::create_directories(root / "new_joint_vecs");
  fs::create_directories(root / "texts");
  std::ofstream train(root / "train.txt"), test(root / "test.txt");
  Rng rng(3);
  for (int i = 0; i < n; ++i) {
    const bool walk = i % 2 == 0;
    const Index T = 44 + 4 * (i % 5);
    Matrix<float> f(T, 263);
    for (Index k = 0; k < f.size(); ++k) f.data()[k] = static_cast<float>((walk ? 1.0 : -1.0) + 0.3 * rng.normal());
    const std::string id = "clip" + std::to_string(i);
    fcm::save_npy(root / "new_joint_vecs" / (id + ".npy"), f.data(), {T, 263});
    std::ofstream(root / "texts" / (id + ".txt"))
        << (walk ? "a person walks#a/DET person/NOUN walk/VERB#0.0#0.0\n" : "someone waves a hand#someone/PRON wave/VERB a/DET hand/NOUN#0.0#0.0\n");
    (i < n * 3 / 4 ? train : test) << id << "\n";
  }
  const std::vector<float> mean(263, 0.0f), stddev(263, 1.0f);
  fcm::save_npy(root / "Mean.npy", mean.data(), {263});
  fcm::save_npy(root / "Std.npy", stddev.data(), {263});
}

fcm::train::EvaluatorTrainConfig tiny_evaluator_config() {
  fcm::train::EvaluatorTrainConfig c;
  c.model.movement_hidden = 8;
  c.model.movement_latent = 8;
  c.model.motion_hidden = 6;
  c.model.text_hidden = 6;
  c.model.coemb = 4;
  c.model.word_dim = 5;
  c.batch_size = 8;
  c.margin = 3.0;  // the scale of a 4-wide embedding; the published 10 suits 512
  c.optim.lr = 1e-2;
  c.optim.min_lr = 1e-2;
  c.optim.clip = 0.0;
  c.optim.steps = 60;
  c.log.every = 1000;
  c.log.checkpoint_every = 0;
  return c;
}

}  // namespace

TEST_CASE("Evaluator training learns to match captions and motions, and resumes bit-exactly", "[eval][evaluator][train]") {
  fcm::test::TempDir tmp("fcm-evaluator-train");
  write_two_kind_dataset(tmp.path / "hml", 32);
  fcm::data::HumanML3DConfig hc;
  const fcm::data::HumanML3DDataset train(tmp.path / "hml", "train", hc), test(tmp.path / "hml", "test", hc);
  REQUIRE(train.size() == 24);
  const auto cfg = tiny_evaluator_config();
  const fcm::motion::Normalizer stats = fcm::motion::Normalizer::load(tmp.path / "hml" / "Mean.npy", tmp.path / "hml" / "Std.npy");
  const fcm::eval::EvaluatorVocabulary vocab = fcm::train::evaluator_vocabulary(train, 1);
  CHECK(vocab.words() == std::vector<std::string>{"unk", "sos", "eos", "a", "hand", "person", "someone", "walk", "wave"});
  fcm::data::BatchConfig bc;
  bc.batch_size = cfg.batch_size;
  bc.drop_last = true;
  bc.pad_to_max = true;
  bc.seed = 5;
  const fcm::data::Batcher<fcm::data::HumanML3DDataset> batcher(train, bc, &stats);

  auto make = [&] {
    T2MEvaluator<double> e(cfg.model, vocab, stats.mean(), stats.stddev());
    fcm::initialize<double>(e, 9);
    return e;
  };
  auto matched_minus_shifted = [&](T2MEvaluator<double>& e) {
    // mean distance of matched pairs minus that of mismatched ones, on the held-out clips
    std::vector<Matrix<double>> motions;
    std::vector<std::vector<Token>> caps;
    for (size_t i = 0; i < test.size(); ++i) {
      motions.push_back(test.motion(i).cast<double>());
      caps.push_back(test.entry(i).captions.front().tokens);
    }
    const Matrix<double> tm = e.encode_text(caps), mm = e.encode_motion(motions);
    double matched = 0, shifted = 0;
    const Index n = tm.rows();
    for (Index i = 0; i < n; ++i) {
      matched += (tm.row(i) - mm.row(i)).norm() / static_cast<double>(n);
      shifted += (tm.row(i) - mm.row((i + 1) % n)).norm() / static_cast<double>(n);  // the other kind
    }
    return matched - shifted;
  };

  T2MEvaluator<double> e = make();
  const double before = matched_minus_shifted(e);
  fcm::train::EvaluatorTrainer<double> trainer(cfg, e, batcher);
  const auto first = trainer.train_step();
  trainer.run(cfg.optim.steps);
  e.set_training(false);
  const double after = matched_minus_shifted(e);
  INFO("matched - shifted distance before " << before << ", after " << after << "; first loss " << first.loss);
  CHECK(after < before - 0.5);

  // 20 steps, a checkpoint, a fresh trainer resuming it for 40 more: the same parameters as 60 in one go
  T2MEvaluator<double> a = make(), b = make();
  fcm::train::EvaluatorTrainer<double> ta(cfg, a, batcher);
  ta.run(20, tmp.path / "ckpt");
  fcm::train::EvaluatorTrainer<double> tb(cfg, b, batcher);
  tb.load(tmp.path / "ckpt");
  CHECK(tb.step() == 20);
  tb.run(60);
  for (auto& [name, p] : fcm::named_parameters<double>(b)) {
    bool same = false;
    for (auto& [name2, q] : fcm::named_parameters<double>(e))
      if (name2 == name) same = (p->value.array() == q->value.array()).all();
    INFO(name);
    CHECK(same);
  }
}

TEST_CASE("Evaluator training config: the paper's defaults, unknown keys refused", "[eval][evaluator][config]") {
  const auto c = fcm::train::parse_evaluator_config(nlohmann::json::object(), "cfg");
  CHECK(c.margin == 10.0);
  CHECK(c.batch_size == 32);
  CHECK(c.optim.lr == 1e-4);
  CHECK(c.optim.clip == 0.5);
  CHECK(c.model.motion_hidden == 1024);
  const auto round = fcm::train::parse_evaluator_config(fcm::train::to_json(c), "cfg");
  CHECK(fcm::train::to_json(round) == fcm::train::to_json(c));
  CHECK_THROWS_WITH(fcm::train::parse_evaluator_config(nlohmann::json{{"model", {{"coemb", 0}}}}, "cfg.json"),
                    Contains("cfg.json: model: coemb must be >= 1"));
  CHECK_THROWS_WITH(fcm::train::parse_evaluator_config(nlohmann::json{{"margn", 3}}, "cfg.json"),
                    Contains("unknown key 'margn'"));
  CHECK_THROWS_WITH(fcm::train::parse_evaluator_config(nlohmann::json{{"batch_size", 1}}, "cfg.json"),
                    Contains("batch_size must be >= 2"));
}
