// The text-motion matching evaluator of Guo et al. 2022 ("T2M evaluator"), the yardstick of FID,
// R-precision, MM-Dist, Diversity and MModality in every text-to-motion table since (docs/evaluator.md).
//
//   motion: raw features [T, 263] -> (x - mean) / std with the evaluator's own statistics -> drop the 4 foot
//           contacts (259) -> zero-pad the batch to max_motion_length frames (196)
//           MovementConvEncoder  Conv1d(259->512, k4 s2 p1) Dropout(0.2) LeakyReLU(0.2)
//                                Conv1d(512->512, k4 s2 p1) Dropout(0.2) LeakyReLU(0.2) Linear(512->512)
//           MotionEncoder        Linear(512->1024) BiGRU(1024, learned h0) over length // 4 latent frames
//                                [h_fwd | h_rev] (2048) Linear(2048->1024) LayerNorm LeakyReLU Linear(1024->512)
//   text:   ['sos'] + word/POS tokens (<= 20) + ['eos'], per token a word vector (300) + Linear(15->300)(POS
//           one-hot), Linear(300->512), BiGRU(512, learned h0), [h_fwd | h_rev] (1024) Linear(1024->512)
//           LayerNorm LeakyReLU Linear(512->512)
//
// Why the batch is zero-padded to 196 frames and not to its longest sample: the second convolution's last
// valid output reads a first-layer output one step past the sample (stride 2, padding 1), and that output
// sees the sample's last frame and the padding zeros. The original always pads to 196, so a sample as long
// as its batch would see conv padding instead of those zeros and its embedding would differ.
//
// Parameter names are torch's state_dict names of the three modules (movement_encoder.main.0.weight, ...),
// except the learned initial state `hidden` [2, 1, H], stored as gru.h0_l0 and gru.h0_l0_reverse [1, H];
// `word_vectors` [V, 300] holds GloVe vectors (fixed) or learned ones. scripts/convert-t2m-evaluator.py
// writes the published checkpoint in this layout.
//
// Directory format ("fcm-t2m-evaluator-1"): evaluator.json (sizes, source), evaluator.safetensors,
// vocabulary.txt (row i of word_vectors is the word on line i + 1), mean.npy and std.npy (dim_pose,).
#pragma once

#include "fcm/core/abi.hpp"
#include "fcm/core/error.hpp"
#include "fcm/core/parameter.hpp"
#include "fcm/core/rng.hpp"
#include "fcm/core/tensor.hpp"
#include "fcm/data/humanml3d.hpp"
#include "fcm/io/atomic_file.hpp"
#include "fcm/io/checkpoint.hpp"
#include "fcm/io/npy.hpp"
#include "fcm/motion/features.hpp"
#include "fcm/nn/activation.hpp"
#include "fcm/nn/conv1d.hpp"
#include "fcm/nn/dropout.hpp"
#include "fcm/nn/gru.hpp"
#include "fcm/nn/linear.hpp"
#include "fcm/nn/norm.hpp"

#include <nlohmann/json.hpp>

#include <algorithm>
#include <array>
#include <filesystem>
#include <fstream>
#include <map>
#include <sstream>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

namespace fcm::inline FCM_ABI::eval {

// ---- The text side's vocabulary of classes (utils/word_vectorizer.py of the original) ---------------------

// The 15 POS classes of the one-hot, in the original's order.
inline constexpr std::array<std::string_view, 15> kEvaluatorPosClasses = {
    "VERB", "NOUN", "DET", "ADP", "NUM", "AUX", "PRON", "ADJ", "ADV",
    "Loc_VIP", "Body_VIP", "Obj_VIP", "Act_VIP", "Desc_VIP", "OTHER"};
inline constexpr Index kEvaluatorPosOther = 14;

// Words whose class replaces the tagger's, checked in this order (location, body part, object, action,
// description), as the original's VIP_dict.
struct VipList {
  Index pos_class;
  std::vector<std::string_view> words;
};
inline const std::array<VipList, 5>& evaluator_vip_lists() {
  static const std::array<VipList, 5> lists = {{
      {9, {"left", "right", "clockwise", "counterclockwise", "anticlockwise", "forward", "back", "backward", "up",
           "down", "straight", "curve"}},
      {10, {"arm", "chin", "foot", "feet", "face", "hand", "mouth", "leg", "waist", "eye", "knee", "shoulder", "thigh"}},
      {11, {"stair", "dumbbell", "chair", "window", "floor", "car", "ball", "handrail", "baseball", "basketball"}},
      {12, {"walk", "run", "swing", "pick", "bring", "kick", "put", "squat", "throw", "hop", "dance", "jump", "turn",
            "stumble", "stop", "sit", "lift", "lower", "raise", "wash", "stand", "kneel", "stroll", "rub", "bend",
            "balance", "flap", "jog", "shuffle", "lean", "rotate", "spin", "spread", "climb"}},
      {13, {"slowly", "carefully", "fast", "careful", "slow", "quickly", "happy", "angry", "sad", "happily", "angrily",
            "sadly"}},
  }};
  return lists;
}

// The one-hot class of a known word: its VIP class if it has one, else its tag's, else OTHER.
inline Index evaluator_pos_class(std::string_view word, std::string_view tag) {
  for (const VipList& l : evaluator_vip_lists())
    if (std::find(l.words.begin(), l.words.end(), word) != l.words.end()) return l.pos_class;
  for (Index k = 0; k < static_cast<Index>(kEvaluatorPosClasses.size()); ++k)
    if (kEvaluatorPosClasses[static_cast<size_t>(k)] == tag) return k;
  return kEvaluatorPosOther;
}

// Words -> rows of word_vectors. 'unk', 'sos' and 'eos' must be present: the original maps unknown words to
// 'unk' and frames every caption with the other two.
class EvaluatorVocabulary {
 public:
  EvaluatorVocabulary() = default;
  explicit EvaluatorVocabulary(std::vector<std::string> words, const std::string& where = "vocabulary")
      : words_(std::move(words)) {
    for (size_t i = 0; i < words_.size(); ++i) {
      if (words_[i].empty()) throw FormatError(where + ": line " + std::to_string(i + 1) + " is empty (expected a word)");
      if (!index_.emplace(words_[i], static_cast<Index>(i)).second)
        throw FormatError(where + ": line " + std::to_string(i + 1) + ": '" + words_[i] + "' appears twice");
    }
    for (const char* w : {"unk", "sos", "eos"})
      if (!index_.count(w)) throw FormatError(where + ": the word '" + std::string(w) + "' is missing (the evaluator needs unk, sos and eos)");
  }

  static EvaluatorVocabulary read(const std::filesystem::path& file) {
    std::ifstream in(file, std::ios::binary);
    if (!in) throw IoError("vocabulary '" + file.string() + "': cannot open");
    std::stringstream ss;
    ss << in.rdbuf();
    const std::string text = ss.str();
    std::vector<std::string> words;
    for (std::string_view line : data::detail::split_lines(text)) words.emplace_back(line);
    return EvaluatorVocabulary(std::move(words), "vocabulary '" + file.string() + "'");
  }

  void write(const std::filesystem::path& file) const {
    std::string text;
    for (const std::string& w : words_) text += w + "\n";
    write_file_atomically(file, text);
  }

  Index size() const { return static_cast<Index>(words_.size()); }
  const std::vector<std::string>& words() const { return words_; }
  // The word's row, or -1.
  Index find(const std::string& word) const {
    const auto it = index_.find(word);
    return it == index_.end() ? -1 : it->second;
  }
  Index unk() const { return find("unk"); }

 private:
  std::vector<std::string> words_;
  std::map<std::string, Index> index_;
};

// ---- Sizes ---------------------------------------------------------------------------------------------

struct T2MEvaluatorConfig {
  Index dim_pose = 263;          // input features; the last 4 (foot contacts) are dropped
  Index movement_hidden = 512;   // dim_movement_enc_hidden
  Index movement_latent = 512;   // dim_movement_latent
  Index motion_hidden = 1024;    // dim_motion_hidden
  Index text_hidden = 512;       // dim_text_hidden
  Index coemb = 512;             // dim_coemb_hidden: both embeddings
  Index word_dim = 300;          // GloVe-300
  Index pos_dim = 15;            // kEvaluatorPosClasses
  Index unit_length = 4;         // motion lengths are cut to multiples of this; the encoder shrinks time x4
  Index max_text_len = 20;       // tokens between sos and eos
  Index max_motion_length = 196; // the zero padding of every motion batch (module comment)
  double dropout = 0.2;          // movement encoder, training only
  double leaky_slope = 0.2;
  std::string source;            // provenance, free text

  Index motion_features() const { return dim_pose - 4; }
  void validate(const std::string& where) const {
    auto positive = [&](Index v, const char* name) {
      if (v < 1) throw ConfigError(where + ": " + name + " must be >= 1, got " + std::to_string(v));
    };
    positive(dim_pose - 4, "dim_pose - 4");
    positive(movement_hidden, "movement_hidden");
    positive(movement_latent, "movement_latent");
    positive(motion_hidden, "motion_hidden");
    positive(text_hidden, "text_hidden");
    positive(coemb, "coemb");
    positive(word_dim, "word_dim");
    if (pos_dim != static_cast<Index>(kEvaluatorPosClasses.size()))
      throw ConfigError(where + ": pos_dim must be " + std::to_string(kEvaluatorPosClasses.size()) + ", got " + std::to_string(pos_dim));
    positive(max_text_len, "max_text_len");
    if (unit_length != 4) throw ConfigError(where + ": unit_length must be 4 (two stride-2 convolutions), got " + std::to_string(unit_length));
    if (max_motion_length < unit_length || max_motion_length % unit_length != 0)
      throw ConfigError(where + ": max_motion_length must be a positive multiple of unit_length, got " + std::to_string(max_motion_length));
    if (!(dropout >= 0.0 && dropout < 1.0)) throw ConfigError(where + ": dropout must be in [0, 1)");
  }
};

namespace detail {
// The original's init_weight: Xavier-normal weights, zero biases, on every Linear and Conv1d.
template <class T>
void xavier_normal_init(Parameter<T>& weight, Index fan_in, Index fan_out) {
  weight.init = Init::xavier_normal(fan_in, fan_out);
}
}  // namespace detail

// ---- Movement encoder ------------------------------------------------------------------------------------

template <class T>
class MovementConvEncoder {
 public:
  struct Context {
    typename Conv1d<T>::Context conv0, conv1;
    typename Dropout<T>::Context drop0, drop1;
    typename LeakyRelu<T>::Context act0, act1;
    typename Linear<T>::Context out;
    Index batch = 0, time = 0;
  };

  MovementConvEncoder() = default;
  MovementConvEncoder(Index in, Index hidden, Index latent, double dropout, double slope)
      : conv0_(Conv1dConfig{in, hidden, 4, 2, 1, 1, true}),
        conv1_(Conv1dConfig{hidden, latent, 4, 2, 1, 1, true}),
        drop0_(dropout),
        drop1_(dropout),
        act_(slope),
        out_(latent, latent) {
    detail::xavier_normal_init(conv0_.weight(), in * 4, hidden * 4);
    detail::xavier_normal_init(conv1_.weight(), hidden * 4, latent * 4);
    detail::xavier_normal_init(out_.weight(), latent, latent);
  }

  Index output_length(Index time) const { return conv1_.output_length(conv0_.output_length(time)); }

  // x [B*T, in] (rows past each sample's length 0) -> [B*T', latent], T' = output_length(T) = T / 4
  Matrix<T> forward(const Matrix<T>& x, Index batch, Index time, Rng& rng, Context* ctx = nullptr) const {
    Context local;
    Context& c = ctx ? *ctx : local;
    const bool keep = ctx != nullptr;
    c.batch = batch;
    c.time = time;
    Matrix<T> h = conv0_.forward(x, batch, time, keep ? &c.conv0 : nullptr);
    h = drop0_.forward(h, rng, keep ? &c.drop0 : nullptr);
    h = act_.forward(h, keep ? &c.act0 : nullptr);
    const Index t1 = conv0_.output_length(time);
    h = conv1_.forward(h, batch, t1, keep ? &c.conv1 : nullptr);
    h = drop1_.forward(h, rng, keep ? &c.drop1 : nullptr);
    h = act_.forward(h, keep ? &c.act1 : nullptr);
    return out_.forward(h, keep ? &c.out : nullptr);
  }

  // d [B*T', latent] -> dx [B*T, in]
  Matrix<T> backward(const Context& c, const Matrix<T>& d) {
    Matrix<T> g = out_.backward(c.out, d);
    g = act_.backward(c.act1, g);
    g = drop1_.backward(c.drop1, g);
    g = conv1_.backward(c.conv1, g);
    g = act_.backward(c.act0, g);
    g = drop0_.backward(c.drop0, g);
    return conv0_.backward(c.conv0, g);
  }

  void train(bool on) {
    drop0_.train(on);
    drop1_.train(on);
  }

  // torch's nn.Sequential indices: main.0 (conv), main.3 (conv), out_net
  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    conv0_.visit_parameters(f, prefix + "main.0.");
    conv1_.visit_parameters(f, prefix + "main.3.");
    out_.visit_parameters(f, prefix + "out_net.");
  }

 private:
  Conv1d<T> conv0_, conv1_;
  Dropout<T> drop0_, drop1_;
  LeakyRelu<T> act_;
  Linear<T> out_;
};

// ---- The co-embedding encoders -----------------------------------------------------------------------

// What the motion and text encoders share: Linear(in -> H), BiGRU(H, learned h0) over each sample's valid
// rows, the two final states side by side, then Linear(2H -> H) LayerNorm LeakyReLU Linear(H -> out).
template <class T>
class BiGruCoEncoder {
 public:
  struct Context {
    typename Linear<T>::Context input_emb;
    typename BiGru<T>::Context gru;
    Padding pad;
    typename Linear<T>::Context out0, out1;
    typename LayerNorm<T>::Context norm;
    typename LeakyRelu<T>::Context act;
  };

  BiGruCoEncoder() = default;
  BiGruCoEncoder(Index in, Index hidden, Index out, double slope)
      : input_emb_(in, hidden),
        gru_(BiGruConfig{hidden, hidden, true, true}),
        out0_(2 * hidden, hidden),
        norm_(hidden),
        act_(slope),
        out1_(hidden, out) {
    detail::xavier_normal_init(input_emb_.weight(), in, hidden);
    detail::xavier_normal_init(out0_.weight(), 2 * hidden, hidden);
    detail::xavier_normal_init(out1_.weight(), hidden, out);
  }

  // x [B*L, in] over pad -> [B, out]
  Matrix<T> forward(const Matrix<T>& x, const Padding& pad, Context* ctx = nullptr) const {
    const bool keep = ctx != nullptr;
    const Matrix<T> e = input_emb_.forward(x, keep ? &ctx->input_emb : nullptr);
    GruOutput<T> g = gru_.forward(e, pad, keep ? &ctx->gru : nullptr);
    if (keep) ctx->pad = pad;
    Matrix<T> h = out0_.forward(g.last, keep ? &ctx->out0 : nullptr);
    h = norm_.forward(h, keep ? &ctx->norm : nullptr);
    h = act_.forward(h, keep ? &ctx->act : nullptr);
    return out1_.forward(h, keep ? &ctx->out1 : nullptr);
  }

  // d [B, out] -> dx [B*L, in]
  Matrix<T> backward(const Context& c, const Matrix<T>& d) {
    Matrix<T> g = out1_.backward(c.out1, d);
    g = act_.backward(c.act, g);
    g = norm_.backward(c.norm, g);
    const Matrix<T> dlast = out0_.backward(c.out0, g);
    const Matrix<T> de = gru_.backward(c.gru, Matrix<T>(), dlast);
    return input_emb_.backward(c.input_emb, de);
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    input_emb_.visit_parameters(f, prefix + "input_emb.");
    gru_.visit_parameters(f, prefix + "gru.");
    out0_.visit_parameters(f, prefix + "output_net.0.");
    norm_.visit_parameters(f, prefix + "output_net.1.");
    out1_.visit_parameters(f, prefix + "output_net.3.");
  }

 private:
  Linear<T> input_emb_;
  BiGru<T> gru_;
  Linear<T> out0_;
  LayerNorm<T> norm_;
  LeakyRelu<T> act_;
  Linear<T> out1_;
};

// The text encoder: (word vector + Linear(POS one-hot)) -> BiGruCoEncoder.
template <class T>
class T2MTextEncoder {
 public:
  struct Context {
    typename Linear<T>::Context pos_emb;
    typename BiGruCoEncoder<T>::Context head;
  };

  T2MTextEncoder() = default;
  T2MTextEncoder(Index word_dim, Index pos_dim, Index hidden, Index out, double slope)
      : pos_emb_(pos_dim, word_dim), head_(word_dim, hidden, out, slope) {
    detail::xavier_normal_init(pos_emb_.weight(), pos_dim, word_dim);
  }

  // words [B*L, word_dim], pos [B*L, pos_dim] over pad -> [B, out]
  Matrix<T> forward(const Matrix<T>& words, const Matrix<T>& pos, const Padding& pad, Context* ctx = nullptr) const {
    const Matrix<T> in = words + pos_emb_.forward(pos, ctx ? &ctx->pos_emb : nullptr);
    return head_.forward(in, pad, ctx ? &ctx->head : nullptr);
  }

  // d [B, out] -> d words [B*L, word_dim] (the POS one-hot is data)
  Matrix<T> backward(const Context& c, const Matrix<T>& d) {
    Matrix<T> dwords = head_.backward(c.head, d);
    pos_emb_.backward(c.pos_emb, dwords);
    return dwords;
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    pos_emb_.visit_parameters(f, prefix + "pos_emb.");
    head_.visit_parameters(f, prefix);
  }

 private:
  Linear<T> pos_emb_;
  BiGruCoEncoder<T> head_;
};

// ---- The evaluator -----------------------------------------------------------------------------------

// A batch of captions as the text encoder reads them.
template <class T>
struct EvaluatorTextBatch {
  std::vector<Index> word_rows;  // [B*L] rows of word_vectors (unk for padding and unknown words)
  Matrix<T> pos_onehot;          // [B*L, 15]
  Padding pad;                   // L = max_text_len + 2; lengths = sos + tokens + eos
};

// A batch of motions as the movement encoder reads them.
template <class T>
struct EvaluatorMotionBatch {
  Matrix<T> x;                 // [B*T, dim_pose - 4], normalised, rows past each length 0
  Index batch = 0, time = 0;   // T >= max_motion_length
  std::vector<Index> lengths;  // frames, multiples of unit_length
};

template <class T>
class T2MEvaluator {
 public:
  struct TextContext {
    EvaluatorTextBatch<T> batch;
    typename T2MTextEncoder<T>::Context text;
  };
  struct MotionContext {
    typename MovementConvEncoder<T>::Context movement;
    typename BiGruCoEncoder<T>::Context motion;
    Index batch = 0, time = 0;
  };

  T2MEvaluator() = default;
  T2MEvaluator(const T2MEvaluatorConfig& cfg, EvaluatorVocabulary vocab, RowVector<double> mean, RowVector<double> stddev)
      : cfg_(checked(cfg)),
        vocab_(std::move(vocab)),
        mean_(std::move(mean)),
        std_(std::move(stddev)),
        word_vectors_("word_vectors", {vocab_.size(), cfg.word_dim}, Init::normal(1.0)),
        movement_(cfg.motion_features(), cfg.movement_hidden, cfg.movement_latent, cfg.dropout, cfg.leaky_slope),
        motion_(cfg.movement_latent, cfg.motion_hidden, cfg.coemb, cfg.leaky_slope),
        text_(cfg.word_dim, cfg.pos_dim, cfg.text_hidden, cfg.coemb, cfg.leaky_slope) {
    if (vocab_.size() == 0) throw ConfigError("T2MEvaluator: the vocabulary is empty");
    if (mean_.cols() != cfg.dim_pose || std_.cols() != cfg.dim_pose)
      throw ShapeError("T2MEvaluator: mean and std need " + std::to_string(cfg.dim_pose) + " values, got " +
                       std::to_string(mean_.cols()) + " and " + std::to_string(std_.cols()));
    for (Index d = 0; d < std_.cols(); ++d)
      if (!(std_(d) > 0.0)) throw ShapeError("T2MEvaluator: std[" + std::to_string(d) + "] must be > 0");
    set_training(false);
  }

  const T2MEvaluatorConfig& config() const { return cfg_; }
  const EvaluatorVocabulary& vocabulary() const { return vocab_; }
  const RowVector<double>& mean() const { return mean_; }
  const RowVector<double>& stddev() const { return std_; }
  Parameter<T>& word_vectors() { return word_vectors_; }

  // Dropout in the movement encoder (the only stochastic layer); off after construction and load.
  void set_training(bool on) {
    training_ = on;
    movement_.train(on);
  }
  bool training() const { return training_; }

  // ---- text ----

  // Each caption as word/POS tokens (HumanML3D's texts/ field 2) -> the encoder's input.
  EvaluatorTextBatch<T> text_batch(const std::vector<std::vector<data::Token>>& captions) const {
    const Index B = static_cast<Index>(captions.size()), L = cfg_.max_text_len + 2;
    EvaluatorTextBatch<T> out;
    out.word_rows.assign(static_cast<size_t>(B * L), vocab_.unk());
    out.pos_onehot = Matrix<T>::Zero(B * L, cfg_.pos_dim);
    std::vector<Index> lengths;
    for (Index b = 0; b < B; ++b) {
      const data::EvaluatorText t = data::evaluator_tokens(captions[static_cast<size_t>(b)], cfg_.max_text_len);
      for (Index i = 0; i < L; ++i) {
        const data::Token& tok = t.tokens[static_cast<size_t>(i)];
        const Index row = vocab_.find(tok.word);
        // As the original: an unknown word reads as 'unk' with class OTHER; a known one keeps its VIP/tag class.
        out.word_rows[static_cast<size_t>(b * L + i)] = row >= 0 ? row : vocab_.unk();
        out.pos_onehot(b * L + i, row >= 0 ? evaluator_pos_class(tok.word, tok.pos) : kEvaluatorPosOther) = T(1);
      }
      lengths.push_back(t.sent_len);
    }
    out.pad = Padding(L, std::move(lengths));
    return out;
  }

  // -> [B, coemb]
  Matrix<T> encode_text(const EvaluatorTextBatch<T>& tb, TextContext* ctx = nullptr) const {
    Matrix<T> words(static_cast<Index>(tb.word_rows.size()), cfg_.word_dim);
    for (Index i = 0; i < words.rows(); ++i) words.row(i) = word_vectors_.value.row(tb.word_rows[static_cast<size_t>(i)]);
    if (ctx) ctx->batch = tb;
    return text_.forward(words, tb.pos_onehot, tb.pad, ctx ? &ctx->text : nullptr);
  }
  Matrix<T> encode_text(const std::vector<std::vector<data::Token>>& captions) const { return encode_text(text_batch(captions)); }

  // Accumulates the text encoder's gradients and, if word_vectors is trainable, the used rows' gradients.
  void backward_text(const TextContext& c, const Matrix<T>& d_embedding) {
    const Matrix<T> dwords = text_.backward(c.text, d_embedding);
    if (!word_vectors_.trainable) return;
    for (Index i = 0; i < dwords.rows(); ++i) {
      // Padded rows carry no gradient (the GRU never read them), so adding them changes nothing.
      word_vectors_.grad.row(c.batch.word_rows[static_cast<size_t>(i)]) += dwords.row(i);
    }
  }

  // ---- motion ----

  // Raw (unnormalised) features [T_i, dim_pose] -> the encoder's input: normalised with the evaluator's
  // statistics, contacts dropped, each length cut to a multiple of unit_length (the original's
  // Text2MotionDatasetV2), zero-padded to max(max_motion_length, longest) frames, or to `time` when given (a
  // reference computed at another padding; see the module comment for why it matters). A clip shorter than
  // one unit is an error naming it (index and length).
  template <class M>
  EvaluatorMotionBatch<T> motion_batch(const std::vector<M>& raw, Index time = -1) const {
    EvaluatorMotionBatch<T> out;
    out.batch = static_cast<Index>(raw.size());
    Index longest = 0;
    for (size_t b = 0; b < raw.size(); ++b) {
      const Index len = (static_cast<Index>(raw[b].rows()) / cfg_.unit_length) * cfg_.unit_length;
      if (raw[b].cols() != cfg_.dim_pose)
        throw ShapeError("T2MEvaluator: motion " + std::to_string(b) + " has " + std::to_string(raw[b].cols()) +
                         " features, expected " + std::to_string(cfg_.dim_pose));
      if (len < cfg_.unit_length)
        throw ShapeError("T2MEvaluator: motion " + std::to_string(b) + " has " + std::to_string(raw[b].rows()) +
                         " frames, fewer than unit_length " + std::to_string(cfg_.unit_length));
      out.lengths.push_back(len);
      longest = std::max(longest, len);
    }
    out.time = time < 0 ? std::max(cfg_.max_motion_length, longest) : time;
    if (out.time < longest || out.time % cfg_.unit_length != 0)
      throw ShapeError("T2MEvaluator: motion padding " + std::to_string(out.time) + " must be a multiple of " +
                       std::to_string(cfg_.unit_length) + " and >= the longest motion (" + std::to_string(longest) + ")");
    const Index F = cfg_.motion_features();
    out.x = Matrix<T>::Zero(out.batch * out.time, F);
    for (Index b = 0; b < out.batch; ++b)
      for (Index t = 0; t < out.lengths[static_cast<size_t>(b)]; ++t)
        for (Index j = 0; j < F; ++j)
          out.x(b * out.time + t, j) = T((static_cast<double>(raw[static_cast<size_t>(b)](t, j)) - mean_(j)) / std_(j));
    return out;
  }

  // -> [B, coemb]. rng: dropout draws in training mode (unused in evaluation).
  Matrix<T> encode_motion(const EvaluatorMotionBatch<T>& mb, Rng& rng, MotionContext* ctx = nullptr) const {
    if (mb.x.rows() != mb.batch * mb.time || mb.x.cols() != cfg_.motion_features())
      throw ShapeError("T2MEvaluator.encode_motion: input is " + std::to_string(mb.x.rows()) + "x" +
                       std::to_string(mb.x.cols()) + ", expected " + std::to_string(mb.batch * mb.time) + "x" +
                       std::to_string(cfg_.motion_features()));
    const Matrix<T> movements = movement_.forward(mb.x, mb.batch, mb.time, rng, ctx ? &ctx->movement : nullptr);
    const Index t4 = movement_.output_length(mb.time);
    std::vector<Index> lengths;
    for (Index l : mb.lengths) lengths.push_back(l / cfg_.unit_length);
    if (ctx) {
      ctx->batch = mb.batch;
      ctx->time = mb.time;
    }
    return motion_.forward(movements, Padding(t4, std::move(lengths)), ctx ? &ctx->motion : nullptr);
  }
  template <class M>
  Matrix<T> encode_motion(const std::vector<M>& raw) const {
    Rng unused(0);
    return encode_motion(motion_batch(raw), unused);
  }

  // Accumulates the movement and motion encoders' gradients; returns d input [B*T, dim_pose - 4].
  Matrix<T> backward_motion(const MotionContext& c, const Matrix<T>& d_embedding) {
    const Matrix<T> dmov = motion_.backward(c.motion, d_embedding);
    return movement_.backward(c.movement, dmov);
  }

  template <class F>
  void visit_parameters(F&& f, const std::string& prefix = "") {
    f(prefix + "word_vectors", word_vectors_);
    movement_.visit_parameters(f, prefix + "movement_encoder.");
    motion_.visit_parameters(f, prefix + "motion_encoder.");
    text_.visit_parameters(f, prefix + "text_encoder.");
  }

  // ---- files ----

  static constexpr const char* kFormat = "fcm-t2m-evaluator-1";

  void save(const std::filesystem::path& dir) {
    std::filesystem::create_directories(dir);
    ModuleSaveOptions opt;
    opt.metadata = {{"format", kFormat}};
    save_module<T>(dir / "evaluator.safetensors", *this, opt);
    vocab_.write(dir / "vocabulary.txt");
    const RowVector<float> mean = mean_.template cast<float>(), stddev = std_.template cast<float>();
    save_npy(dir / "mean.npy", mean.data(), {cfg_.dim_pose});
    save_npy(dir / "std.npy", stddev.data(), {cfg_.dim_pose});
    write_file_atomically(dir / "evaluator.json", config_json(cfg_).dump(1) + "\n");
  }

  static T2MEvaluator load(const std::filesystem::path& dir) {
    if (!std::filesystem::is_directory(dir)) throw IoError("evaluator '" + dir.string() + "': not a directory");
    const T2MEvaluatorConfig cfg = read_config(dir / "evaluator.json");
    EvaluatorVocabulary vocab = EvaluatorVocabulary::read(dir / "vocabulary.txt");
    const motion::Normalizer stats = motion::Normalizer::load(dir / "mean.npy", dir / "std.npy", cfg.dim_pose);
    T2MEvaluator e(cfg, std::move(vocab), stats.mean(), stats.stddev());
    load_module<T>(dir / "evaluator.safetensors", e);
    return e;
  }

  static nlohmann::json config_json(const T2MEvaluatorConfig& c) {
    return nlohmann::json{{"format", kFormat},
                          {"dim_pose", c.dim_pose},
                          {"movement_hidden", c.movement_hidden},
                          {"movement_latent", c.movement_latent},
                          {"motion_hidden", c.motion_hidden},
                          {"text_hidden", c.text_hidden},
                          {"coemb", c.coemb},
                          {"word_dim", c.word_dim},
                          {"pos_dim", c.pos_dim},
                          {"unit_length", c.unit_length},
                          {"max_text_len", c.max_text_len},
                          {"max_motion_length", c.max_motion_length},
                          {"dropout", c.dropout},
                          {"leaky_slope", c.leaky_slope},
                          {"source", c.source}};
  }

  // evaluator.json: every key optional except format; an unknown key or a wrong type is an error naming it.
  static T2MEvaluatorConfig read_config(const std::filesystem::path& file) {
    const std::string where = "evaluator config '" + file.string() + "'";
    std::ifstream in(file, std::ios::binary);
    if (!in) throw IoError(where + ": cannot open");
    nlohmann::json j;
    try {
      j = nlohmann::json::parse(in);
    } catch (const nlohmann::json::exception& e) {
      throw FormatError(where + ": not valid JSON (" + e.what() + ")");
    }
    if (!j.is_object()) throw FormatError(where + ": expected a JSON object");
    if (!j.contains("format") || !j["format"].is_string() || j["format"].template get<std::string>() != kFormat)
      throw FormatError(where + ": field 'format' must be \"" + std::string(kFormat) + "\"");
    T2MEvaluatorConfig c;
    const std::map<std::string, Index*> ints = {
        {"dim_pose", &c.dim_pose},       {"movement_hidden", &c.movement_hidden}, {"movement_latent", &c.movement_latent},
        {"motion_hidden", &c.motion_hidden}, {"text_hidden", &c.text_hidden},   {"coemb", &c.coemb},
        {"word_dim", &c.word_dim},       {"pos_dim", &c.pos_dim},                 {"unit_length", &c.unit_length},
        {"max_text_len", &c.max_text_len}, {"max_motion_length", &c.max_motion_length}};
    const std::map<std::string, double*> reals = {{"dropout", &c.dropout}, {"leaky_slope", &c.leaky_slope}};
    for (const auto& [key, value] : j.items()) {
      if (key == "format") continue;
      if (key == "source") {
        if (!value.is_string()) throw FormatError(where + ": field 'source' must be a string");
        c.source = value.template get<std::string>();
      } else if (ints.count(key)) {
        if (!value.is_number_integer()) throw FormatError(where + ": field '" + key + "' must be an integer");
        *ints.at(key) = value.template get<Index>();
      } else if (reals.count(key)) {
        if (!value.is_number()) throw FormatError(where + ": field '" + key + "' must be a number");
        *reals.at(key) = value.template get<double>();
      } else {
        throw FormatError(where + ": unknown field '" + key + "'");
      }
    }
    c.validate(where);
    return c;
  }

 private:
  static const T2MEvaluatorConfig& checked(const T2MEvaluatorConfig& c) {
    c.validate("T2MEvaluatorConfig");
    return c;
  }

  T2MEvaluatorConfig cfg_;
  EvaluatorVocabulary vocab_;
  RowVector<double> mean_, std_;
  Parameter<T> word_vectors_;
  MovementConvEncoder<T> movement_;
  BiGruCoEncoder<T> motion_;
  T2MTextEncoder<T> text_;
  bool training_ = false;
};

}  // namespace fcm::inline FCM_ABI::eval
