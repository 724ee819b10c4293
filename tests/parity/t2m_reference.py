"""A torch reference of the text-motion matching evaluator of Guo et al. 2022 (EricGuo5513/text-to-motion), written
from its networks/modules.py (MovementConvEncoder, MotionEncoderBiGRUCo, TextEncoderBiGRUCo),
networks/evaluator_wrapper.py (EvaluatorModelWrapper.get_co_embeddings), utils/word_vectorizer.py
(POS_enumerator, the VIP lists, WordVectorizer.__getitem__) and data/dataset.py (Text2MotionDatasetV2.__getitem__).
The modules keep the original attribute layout, so the original state_dicts load with load_state_dict as they
are: main.{0,3} (the two convolutions; 1, 2, 4, 5 are Dropout / LeakyReLU), out_net, input_emb, pos_emb, gru,
output_net.{0,1,3} (Linear, LayerNorm, -, Linear) and the learned initial state `hidden` [2, 1, H].

Used by gen_t2m_evaluator.py; also reads a directory written by scripts/convert-t2m-evaluator.py back
(load_converted) so the conversion can be checked end to end.
"""
import json
import os

import numpy as np
import torch
from torch.nn.utils.rnn import pack_padded_sequence

# utils/word_vectorizer.py: POS_enumerator, in index order (the one-hot has len(POS_ENUMERATOR) = 15 entries).
POS_ENUMERATOR = ["VERB", "NOUN", "DET", "ADP", "NUM", "AUX", "PRON", "ADJ", "ADV",
                  "Loc_VIP", "Body_VIP", "Obj_VIP", "Act_VIP", "Desc_VIP", "OTHER"]

# utils/word_vectorizer.py: VIP_dict, searched in this order; the first list holding the word wins ('dance' is
# listed twice in Act_list, which changes nothing).
VIP_LISTS = [
    ("Loc_VIP", ("left", "right", "clockwise", "counterclockwise", "anticlockwise", "forward", "back", "backward",
                 "up", "down", "straight", "curve")),
    ("Body_VIP", ("arm", "chin", "foot", "feet", "face", "hand", "mouth", "leg", "waist", "eye", "knee", "shoulder",
                  "thigh")),
    ("Obj_VIP", ("stair", "dumbbell", "chair", "window", "floor", "car", "ball", "handrail", "baseball",
                 "basketball")),
    ("Act_VIP", ("walk", "run", "swing", "pick", "bring", "kick", "put", "squat", "throw", "hop", "dance", "jump",
                 "turn", "stumble", "dance", "stop", "sit", "lift", "lower", "raise", "wash", "stand", "kneel",
                 "stroll", "rub", "bend", "balance", "flap", "jog", "shuffle", "lean", "rotate", "spin", "spread",
                 "climb")),
    ("Desc_VIP", ("slowly", "carefully", "fast", "careful", "slow", "quickly", "happy", "angry", "sad", "happily",
                  "angrily", "sadly")),
]

MAX_TEXT_LEN = 20
UNIT_LENGTH = 4


# ---- text input ------------------------------------------------------------------------------------------

class WordVectorizer:
    """token 'word/POS' -> (word vector, POS one-hot), as the original WordVectorizer.__getitem__:
    a word in the vocabulary gets its vector and the class of the first VIP list holding it, else its tagger POS
    (a POS outside POS_ENUMERATOR counts as OTHER); a word outside the vocabulary gets the vector of 'unk' and
    OTHER, whatever its POS and even if it is a VIP word. The token must split on '/' into exactly two parts."""

    def __init__(self, words, vectors):
        vectors = np.asarray(vectors)
        self.word2vec = {w: vectors[i] for i, w in enumerate(words)}
        self.dim = vectors.shape[1]

    @staticmethod
    def pos_onehot(pos):
        v = np.zeros(len(POS_ENUMERATOR))
        v[POS_ENUMERATOR.index(pos) if pos in POS_ENUMERATOR else POS_ENUMERATOR.index("OTHER")] = 1
        return v

    def __getitem__(self, token):
        word, pos = token.split("/")  # raises unless exactly one '/', like the original
        if word not in self.word2vec:
            return self.word2vec["unk"], self.pos_onehot("OTHER")
        vip = next((cls for cls, words in VIP_LISTS if word in words), None)
        return self.word2vec[word], self.pos_onehot(vip if vip is not None else pos)


def evaluator_tokens(tokens, max_text_len=MAX_TEXT_LEN):
    """Text2MotionDatasetV2.__getitem__: fewer than max_text_len tokens -> sos + tokens + eos, padded with
    'unk/OTHER' to max_text_len + 2; otherwise the first max_text_len tokens + sos/eos. sent_len counts sos and
    eos (so it is at most max_text_len + 2)."""
    tokens = list(tokens)
    if len(tokens) < max_text_len:
        tokens = ["sos/OTHER"] + tokens + ["eos/OTHER"]
        sent_len = len(tokens)
        tokens += ["unk/OTHER"] * (max_text_len + 2 - sent_len)
    else:
        tokens = ["sos/OTHER"] + tokens[:max_text_len] + ["eos/OTHER"]
        sent_len = len(tokens)
    return tokens, sent_len


def caption_inputs(vectorizer, captions, max_text_len=MAX_TEXT_LEN):
    """captions: lists of 'word/POS' -> word_embs [B, L+2, W], pos_ohot [B, L+2, 15] (numpy float64), cap_lens [B]."""
    embs, ohots, lens = [], [], []
    for tokens in captions:
        padded, n = evaluator_tokens(tokens, max_text_len)
        pairs = [vectorizer[t] for t in padded]
        embs.append(np.stack([np.asarray(w, dtype=np.float64) for w, _ in pairs]))
        ohots.append(np.stack([p for _, p in pairs]))
        lens.append(n)
    return np.stack(embs), np.stack(ohots), np.array(lens, dtype=np.int64)


# ---- the encoders ----------------------------------------------------------------------------------------

class MovementConvEncoder(torch.nn.Module):
    """[B, T, in] -> [B, T', out], T' = T // 4 for T a multiple of 4 (two Conv1d k4 s2 p1); over the whole padded
    batch, so frames past a sample's length (zeros after normalisation) reach its last movement tokens."""

    def __init__(self, input_size, hidden_size, output_size):
        super().__init__()
        self.main = torch.nn.Sequential(
            torch.nn.Conv1d(input_size, hidden_size, 4, 2, 1), torch.nn.Dropout(0.2), torch.nn.LeakyReLU(0.2),
            torch.nn.Conv1d(hidden_size, output_size, 4, 2, 1), torch.nn.Dropout(0.2), torch.nn.LeakyReLU(0.2))
        self.out_net = torch.nn.Linear(output_size, output_size)

    def forward(self, x):
        return self.out_net(self.main(x.transpose(1, 2)).transpose(1, 2))


class _BiGruHead(torch.nn.Module):
    """Shared tail: bidirectional GRU (learned initial state, over each sample's valid steps) -> forward and
    reverse final states concatenated -> Linear(2H, H) -> LayerNorm -> LeakyReLU(0.2) -> Linear(H, out)."""

    def __init__(self, hidden_size, output_size):
        super().__init__()
        self.gru = torch.nn.GRU(hidden_size, hidden_size, batch_first=True, bidirectional=True)
        self.output_net = torch.nn.Sequential(
            torch.nn.Linear(2 * hidden_size, hidden_size), torch.nn.LayerNorm(hidden_size), torch.nn.LeakyReLU(0.2),
            torch.nn.Linear(hidden_size, output_size))
        self.hidden_size = hidden_size
        self.hidden = torch.nn.Parameter(torch.randn(2, 1, hidden_size))

    def _encode(self, x, lengths):
        lengths = torch.as_tensor(lengths, dtype=torch.int64).cpu()
        seq = pack_padded_sequence(x, lengths, batch_first=True, enforce_sorted=False)  # per sample as sorted
        _, h_n = self.gru(seq, self.hidden.expand(2, x.shape[0], self.hidden_size).contiguous())
        return self.output_net(torch.cat([h_n[0], h_n[1]], dim=-1))


class MotionEncoderBiGRUCo(_BiGruHead):
    def __init__(self, input_size, hidden_size, output_size):
        super().__init__(hidden_size, output_size)
        self.input_emb = torch.nn.Linear(input_size, hidden_size)

    def forward(self, movements, m_lens):
        return self._encode(self.input_emb(movements), m_lens)


class TextEncoderBiGRUCo(_BiGruHead):
    def __init__(self, word_size, pos_size, hidden_size, output_size):
        super().__init__(hidden_size, output_size)
        self.pos_emb = torch.nn.Linear(pos_size, word_size)
        self.input_emb = torch.nn.Linear(word_size, hidden_size)

    def forward(self, word_embs, pos_ohot, cap_lens):
        return self._encode(self.input_emb(word_embs + self.pos_emb(pos_ohot)), cap_lens)


def build(sizes):
    """sizes: the evaluator.json keys -> (movement, motion, text) encoders, in eval mode."""
    movement = MovementConvEncoder(sizes["dim_pose"] - 4, sizes["movement_hidden"], sizes["movement_latent"])
    motion = MotionEncoderBiGRUCo(sizes["movement_latent"], sizes["motion_hidden"], sizes["coemb"])
    text = TextEncoderBiGRUCo(sizes["word_dim"], sizes["pos_dim"], sizes["text_hidden"], sizes["coemb"])
    return movement.eval(), motion.eval(), text.eval()


def co_embeddings(movement, motion, text, word_embs, pos_ohot, cap_lens, motions, m_lens, unit_length=UNIT_LENGTH):
    """EvaluatorModelWrapper.get_co_embeddings without the no_grad / float() (so gradients and float64 work):
    motions [B, T, dim_pose] already normalised, padded rows 0. The batch is reordered by m_lens, longest first
    (np.argsort(m_lens)[::-1], as the original); the movement encoder runs over the whole padded batch without
    the last 4 features; the motion encoder over m_lens // unit_length movement tokens; the text encoder over
    cap_lens; the text embeddings are put in the motions' order. Returns (text_emb, motion_emb, align_idx): row r
    of both belongs to input sample align_idx[r] (the original returns them in this order too)."""
    align = np.argsort(np.asarray(m_lens).tolist())[::-1].copy()
    idx = torch.as_tensor(align)
    lens = torch.as_tensor(np.asarray(m_lens), dtype=torch.int64)[idx]
    movements = movement(motions[idx][..., :-4])
    motion_emb = motion(movements, lens // unit_length)
    text_emb = text(word_embs, pos_ohot, cap_lens)[idx]
    return text_emb, motion_emb, align


def embeddings_in_input_order(movement, motion, text, word_embs, pos_ohot, cap_lens, motions, m_lens,
                              unit_length=UNIT_LENGTH):
    t, m, align = co_embeddings(movement, motion, text, word_embs, pos_ohot, cap_lens, motions, m_lens, unit_length)
    inv = torch.as_tensor(np.argsort(align))
    return t[inv], m[inv], align


def normalise(raw, lengths, mean, std):
    """(raw - mean) / std on each sample's first lengths[b] frames; frames past the length are 0, as the dataset
    pads with zeros after normalising."""
    out = (raw - mean) / std
    mask = torch.arange(raw.shape[1])[None, :] < torch.as_tensor(lengths)[:, None]
    return out * mask[..., None].to(out.dtype)


# ---- the converted directory -----------------------------------------------------------------------------

def read_safetensors(path):
    with open(path, "rb") as f:
        data = f.read()
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8:8 + n].decode("utf-8"))
    base = 8 + n
    out = {}
    for name, e in header.items():
        if name == "__metadata__":
            continue
        assert e["dtype"] == "F32", (name, e["dtype"])
        b, end = e["data_offsets"]
        out[name] = np.frombuffer(data[base + b:base + end], dtype="<f4").reshape(e["shape"]).copy()
    return out, header.get("__metadata__", {})


def state_dicts_from_converted(tensors):
    """The converted names -> the original three state_dicts (h0_l0 / h0_l0_reverse stacked back into hidden)."""
    sds = {m: {} for m in ("movement_encoder", "motion_encoder", "text_encoder")}
    for name, a in tensors.items():
        if name == "word_vectors":
            continue
        module, key = name.split(".", 1)
        if key in ("gru.h0_l0", "gru.h0_l0_reverse"):
            continue
        sds[module][key] = torch.from_numpy(a)
    for module in ("motion_encoder", "text_encoder"):
        sds[module]["hidden"] = torch.from_numpy(
            np.stack([tensors[f"{module}.gru.h0_l0"], tensors[f"{module}.gru.h0_l0_reverse"]]))
    return sds


def load_converted(folder, dtype=torch.float64):
    """-> dict(config, movement, motion, text, vectorizer, mean, std) from a converted evaluator directory."""
    with open(os.path.join(folder, "evaluator.json"), encoding="utf-8") as f:
        config = json.load(f)
    tensors, _ = read_safetensors(os.path.join(folder, "evaluator.safetensors"))
    with open(os.path.join(folder, "vocabulary.txt"), encoding="utf-8") as f:
        words = f.read().split("\n")[:-1]
    assert len(words) == tensors["word_vectors"].shape[0]
    movement, motion, text = build(config)
    sds = state_dicts_from_converted(tensors)
    for module, m in (("movement_encoder", movement), ("motion_encoder", motion), ("text_encoder", text)):
        m.load_state_dict(sds[module], strict=True)
        m.to(dtype)
    return {"config": config, "movement": movement, "motion": motion, "text": text,
            "vectorizer": WordVectorizer(words, tensors["word_vectors"].astype(np.float64)),
            "mean": np.load(os.path.join(folder, "mean.npy")), "std": np.load(os.path.join(folder, "std.npy"))}
