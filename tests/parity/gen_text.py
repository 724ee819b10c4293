"""Parity fixtures for the learned word-level text encoder: include/fcm/text/vocabulary.hpp (tokenizer, vocabulary
order, <bos> and padding) and include/fcm/text/word_encoder.hpp (WordTextEncoder).
Regenerate: /usr/bin/python3 tests/parity/gen_text.py
The torch model is written from the architecture in docs/text.md, in float64, eval mode (dropout off):
nn.Embedding + learned positions -> pre-LN transformer layers with key padding -> LayerNorm, padded rows 0.
Its transformer layer is checked here against torch.nn.TransformerEncoderLayer(norm_first=True) before any
fixture is written, so the fixture is torch's own layer, not only our reading of it."""
import collections
import math
import re

import torch
import torch.nn.functional as F

from fixture_io import grads_of, params_of, save_case

torch.manual_seed(0)
torch.set_default_dtype(torch.float64)

PAD, UNK, BOS = 0, 1, 2


def tokenize(caption):
    """The C++ tokenizer's rule for ASCII text: lower-case runs of letters and digits, inner apostrophes kept."""
    return re.findall(r"[a-z0-9]+(?:'[a-z0-9]+)*", caption.lower())


def build_vocab(captions, min_count):
    counts = collections.Counter(w for c in captions for w in tokenize(c))
    words = sorted((w for w, n in counts.items() if n >= min_count), key=lambda w: (-counts[w], w))
    return ["<pad>", "<unk>", "<bos>"] + words


def encode(vocab, caption, max_tokens):
    index = {w: i for i, w in enumerate(vocab)}
    return [BOS] + [index.get(w, UNK) for w in tokenize(caption)][: max_tokens - 1]


def valid_mask(time, lengths):
    return torch.arange(time)[None, :] < torch.tensor(lengths)[:, None]  # [B, T] bool


class Attention(torch.nn.Module):
    def __init__(self, dim, heads):
        super().__init__()
        self.heads, self.hd = heads, dim // heads
        self.q_proj = torch.nn.Linear(dim, dim)
        self.k_proj = torch.nn.Linear(dim, dim)
        self.v_proj = torch.nn.Linear(dim, dim)
        self.out_proj = torch.nn.Linear(dim, dim)

    def forward(self, x, mask):  # x [B, T, d], mask [B, T]
        b, t, d = x.shape
        split = lambda m: m.view(b, t, self.heads, self.hd).transpose(1, 2)  # [B, H, T, hd]
        q, k, v = split(self.q_proj(x)), split(self.k_proj(x)), split(self.v_proj(x))
        s = (q @ k.transpose(-1, -2) / math.sqrt(self.hd)).masked_fill(~mask[:, None, None, :], float("-inf"))
        o = (torch.softmax(s, dim=-1) @ v).transpose(1, 2).reshape(b, t, d)
        return self.out_proj(o) * mask[..., None]


class Mlp(torch.nn.Module):
    def __init__(self, d, h):
        super().__init__()
        self.fc1 = torch.nn.Linear(d, h)
        self.fc2 = torch.nn.Linear(h, d)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class TransformerLayer(torch.nn.Module):
    def __init__(self, dim, heads, hidden):
        super().__init__()
        self.norm1 = torch.nn.LayerNorm(dim)
        self.attn = Attention(dim, heads)
        self.norm2 = torch.nn.LayerNorm(dim)
        self.mlp = Mlp(dim, hidden)

    def forward(self, x, mask):
        x = x + self.attn(self.norm1(x), mask)
        x = x + self.mlp(self.norm2(x))
        return x * mask[..., None]


class WordTextEncoder(torch.nn.Module):
    def __init__(self, vocab, dim, heads, hidden, layers, max_len):
        super().__init__()
        self.embed = torch.nn.Embedding(vocab, dim)
        self.pos = torch.nn.Module()
        self.pos.weight = torch.nn.Parameter(torch.zeros(max_len, dim))
        self.layers = torch.nn.ModuleList([TransformerLayer(dim, heads, hidden) for _ in range(layers)])
        self.norm = torch.nn.LayerNorm(dim)

    def forward(self, ids, lengths):  # ids [B, T]
        mask = valid_mask(ids.shape[1], lengths)
        x = (self.embed(ids) + self.pos.weight[: ids.shape[1]]) * mask[..., None]
        for layer in self.layers:
            x = layer(x, mask)
        return self.norm(x) * mask[..., None]


def randomize(module):  # non-trivial values, so a transposed weight or a lost bias shows; norm scales near 1
    for name, p in module.named_parameters():
        with torch.no_grad():
            norm_scale = p.dim() == 1 and name.endswith("weight")
            p.copy_(torch.randn_like(p) * (0.3 if norm_scale else 0.5) + (1.0 if norm_scale else 0.0))


def check_against_torch_layer():
    """Our pre-LN layer equals torch.nn.TransformerEncoderLayer(norm_first=True) on every valid row."""
    dim, heads, hidden, lengths = 8, 2, 16, [5, 3]
    ours = TransformerLayer(dim, heads, hidden)
    randomize(ours)
    ref = torch.nn.TransformerEncoderLayer(dim, heads, hidden, dropout=0.0, batch_first=True, norm_first=True,
                                           activation=lambda x: F.gelu(x, approximate="tanh"))
    with torch.no_grad():
        ref.self_attn.in_proj_weight.copy_(torch.cat([ours.attn.q_proj.weight, ours.attn.k_proj.weight, ours.attn.v_proj.weight]))
        ref.self_attn.in_proj_bias.copy_(torch.cat([ours.attn.q_proj.bias, ours.attn.k_proj.bias, ours.attn.v_proj.bias]))
        ref.self_attn.out_proj.weight.copy_(ours.attn.out_proj.weight)
        ref.self_attn.out_proj.bias.copy_(ours.attn.out_proj.bias)
        for dst, src in ((ref.norm1, ours.norm1), (ref.norm2, ours.norm2), (ref.linear1, ours.mlp.fc1), (ref.linear2, ours.mlp.fc2)):
            dst.weight.copy_(src.weight)
            dst.bias.copy_(src.bias)
    ref.train()  # training mode with dropout 0: the plain path, not the nested-tensor fast path
    x = torch.randn(2, 5, dim)
    mask = valid_mask(5, lengths)
    a, b = ours(x, mask), ref(x, src_key_padding_mask=~mask)
    for i, n in enumerate(lengths):
        err = (a[i, :n] - b[i, :n]).abs().max().item()
        assert err < 1e-12, f"own transformer layer differs from torch.nn.TransformerEncoderLayer by {err}"


check_against_torch_layer()

# Captions of different lengths with case, punctuation, a possessive, a hyphen and a word seen once (min_count 2
# makes it <unk>); max_tokens 9 truncates the longest one. The positional table (max_len 12) is longer than the
# batch, so only its first rows may receive gradient.
captions = [
    "A person walks forward, then turns LEFT.",
    "someone waves their right hand",
    "a person waves",
    "Someone's left hand waves bye-bye; the person then walks forward and turns right",
]
min_count, max_tokens = 2, 9
dim, heads, hidden, layers, max_len = 8, 2, 16, 2, 12
vocab = build_vocab(captions, min_count)
ids_per = [encode(vocab, c, max_tokens) for c in captions]
lengths = [len(i) for i in ids_per]
time = max(lengths)
ids = torch.tensor([i + [PAD] * (time - len(i)) for i in ids_per])

enc = WordTextEncoder(len(vocab), dim, heads, hidden, layers, max_len)
randomize(enc)
y = enc(ids, lengths)
dy = torch.randn_like(y)
(y * dy).sum().backward()
save_case("text_word_encoder", {"ids": ids, "lengths": torch.tensor(lengths), "y": y, "dy": dy, **params_of(enc), **grads_of(enc)},
          {"captions": captions, "vocab": vocab, "min_count": min_count, "max_tokens": max_tokens, "dim": dim, "heads": heads,
           "mlp_hidden": hidden, "layers": layers, "max_len": max_len})
