"""Parity fixtures for the pre-LN TransformerLayer (transformer_*) and the motion VAE's encoder and decoder
(vae_*): include/fcm/nn/transformer.hpp, include/fcm/repr/vae.hpp.
Regenerate: /usr/bin/python3 tests/parity/gen_vae.py
The torch modules below are written from the architecture in docs/repr.md ("VAE"), in float64, eval mode
(dropout off). Padding is a boolean mask: padded keys get -inf scores, padded rows are multiplied by 0 after
each block, and the convolutions read padded rows as zeros."""
import math

import torch
import torch.nn.functional as F

from fixture_io import grads_of, params_of, save_case

torch.manual_seed(0)
torch.set_default_dtype(torch.float64)


def valid_mask(time, lengths):
    return torch.arange(time)[None, :] < torch.tensor(lengths)[:, None]  # [B, T] bool


class RMSNorm(torch.nn.Module):
    def __init__(self, dim, eps=1e-6):
        super().__init__()
        self.eps = eps
        self.weight = torch.nn.Parameter(torch.ones(dim))

    def forward(self, x):
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


class Attention(torch.nn.Module):
    def __init__(self, dim, heads, qk_norm):
        super().__init__()
        self.heads, self.hd = heads, dim // heads
        self.q_proj = torch.nn.Linear(dim, dim)
        self.k_proj = torch.nn.Linear(dim, dim)
        self.v_proj = torch.nn.Linear(dim, dim)
        self.out_proj = torch.nn.Linear(dim, dim)
        self.qk_norm = qk_norm
        if qk_norm:
            self.q_norm = RMSNorm(self.hd)
            self.k_norm = RMSNorm(self.hd)

    def forward(self, x, mask):  # x [B, T, d], mask [B, T]
        b, t, d = x.shape
        split = lambda m: m.view(b, t, self.heads, self.hd)
        q, k, v = split(self.q_proj(x)), split(self.k_proj(x)), split(self.v_proj(x))
        if self.qk_norm:
            q, k = self.q_norm(q), self.k_norm(k)
        q, k, v = q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)  # [B, H, T, hd]
        s = q @ k.transpose(-1, -2) / math.sqrt(self.hd)
        s = s.masked_fill(~mask[:, None, None, :], float("-inf"))
        o = (torch.softmax(s, dim=-1) @ v).transpose(1, 2).reshape(b, t, d)
        return self.out_proj(o) * mask[..., None]


class Mlp(torch.nn.Module):
    def __init__(self, d, h):
        super().__init__()
        self.fc1 = torch.nn.Linear(d, h)
        self.act = torch.nn.GELU(approximate="tanh")
        self.fc2 = torch.nn.Linear(h, d)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class TransformerLayer(torch.nn.Module):
    def __init__(self, dim, heads, hidden, qk_norm=False):
        super().__init__()
        self.norm1 = torch.nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, qk_norm)
        self.norm2 = torch.nn.LayerNorm(dim)
        self.mlp = Mlp(dim, hidden)

    def forward(self, x, mask):
        x = x + self.attn(self.norm1(x), mask)
        x = x + self.mlp(self.norm2(x))
        return x * mask[..., None]


class SkipTransformer(torch.nn.Module):
    def __init__(self, dim, heads, hidden, layers):
        super().__init__()
        k = layers // 2
        self.input_blocks = torch.nn.ModuleList([TransformerLayer(dim, heads, hidden) for _ in range(k)])
        self.middle_block = TransformerLayer(dim, heads, hidden) if layers % 2 else None
        self.output_blocks = torch.nn.ModuleList([TransformerLayer(dim, heads, hidden) for _ in range(k)])
        self.linear_blocks = torch.nn.ModuleList([torch.nn.Linear(2 * dim, dim) for _ in range(k)])
        self.norm = torch.nn.LayerNorm(dim)

    def forward(self, x, mask):
        skips = []
        for blk in self.input_blocks:
            x = blk(x, mask)
            skips.append(x)
        if self.middle_block is not None:
            x = self.middle_block(x, mask)
        for blk, lin in zip(self.output_blocks, self.linear_blocks):
            x = blk(lin(torch.cat([x, skips.pop()], dim=-1)), mask)
        return self.norm(x) * mask[..., None]


class PosEmb(torch.nn.Module):
    def __init__(self, max_len, dim):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(max_len, dim))

    def forward(self, x):
        return x + self.weight[: x.shape[1]]


def masked_conv(conv, x, mask_in, mask_out):  # x [B, T, C]
    y = conv((x * mask_in[..., None]).transpose(1, 2)).transpose(1, 2)
    return y * mask_out[..., None]


def halve(time, lengths):
    return time // 2, [l // 2 for l in lengths]


class Encoder(torch.nn.Module):
    def __init__(self, inp, d, heads, hidden, layers, max_len):
        super().__init__()
        self.input_proj = torch.nn.Linear(inp, d)
        self.down = torch.nn.ModuleList([torch.nn.Conv1d(d, d, 4, stride=2, padding=1) for _ in range(2)])
        self.pos_emb = PosEmb(max_len, d)
        self.transformer = SkipTransformer(d, heads, hidden, layers)

    def forward(self, x, time, lengths):
        h = self.input_proj(x)
        for conv in self.down:
            t2, l2 = halve(time, lengths)
            h = F.gelu(masked_conv(conv, h, valid_mask(time, lengths), valid_mask(t2, l2)), approximate="tanh")
            time, lengths = t2, l2
        return self.transformer(self.pos_emb(h), valid_mask(time, lengths))


def resample(h, lin, lout, tout):  # per sample: valid rows lin[b] -> lout[b] rows, linear, align_corners=False
    rows = []
    for b in range(h.shape[0]):
        seg = h[b : b + 1, : lin[b]].transpose(1, 2)  # [1, C, L]
        up = F.interpolate(seg, size=lout[b], mode="linear", align_corners=False).transpose(1, 2)[0]
        rows.append(torch.cat([up, torch.zeros(tout - lout[b], h.shape[2])], dim=0))
    return torch.stack(rows)


class Decoder(torch.nn.Module):
    def __init__(self, latent, d, out, heads, hidden, layers, max_len):
        super().__init__()
        self.input_proj = torch.nn.Linear(latent, d)
        self.pos_emb = PosEmb(max_len, d)
        self.transformer = SkipTransformer(d, heads, hidden, layers)
        self.up = torch.nn.ModuleList([torch.nn.Conv1d(d, d, 3, padding=1) for _ in range(2)])
        self.output_proj = torch.nn.Linear(d, out)

    def forward(self, z, time, lengths):
        stages = [(time, lengths)]
        for _ in range(2):
            stages.append(halve(*stages[-1]))
        tn, ln = stages[2]
        h = self.transformer(self.pos_emb(self.input_proj(z)), valid_mask(tn, ln))
        for conv, (t, l), (_, lprev) in zip(self.up, [stages[1], stages[0]], [stages[2], stages[1]]):
            h = resample(h, lprev, l, t)
            m = valid_mask(t, l)
            h = F.gelu(masked_conv(conv, h, m, m), approximate="tanh")
        return self.output_proj(h) * valid_mask(time, lengths)[..., None]


def randomize(module):  # non-trivial values, so a transposed weight or a lost bias shows; norm scales near 1
    for name, p in module.named_parameters():
        with torch.no_grad():
            norm_scale = p.dim() == 1 and name.endswith("weight")
            p.copy_(torch.randn_like(p) * (0.3 if norm_scale else 0.5) + (1.0 if norm_scale else 0.0))


def run(name, module, x, forward, pad_value, meta):
    """forward(x) -> y [B, T, D]; x's padded rows are filled with pad_value to show they have no influence."""
    randomize(module)
    x = x.clone().requires_grad_(True)
    y = forward(x)
    dy = torch.randn_like(y)
    (y * dy).sum().backward()
    save_case(name, {"x": x, "y": y, "dy": dy, "dx": x.grad, **params_of(module), **grads_of(module)}, meta)


def fill_padding(x, lengths, value):
    x = x.clone()
    for b, l in enumerate(lengths):
        x[b, l:] = value
    return x


# TransformerLayer: d 8, 2 heads, MLP 16, T 5, lengths [5, 3].
for qk in (False, True):
    layer = TransformerLayer(8, 2, 16, qk)
    lengths = [5, 3]
    x = fill_padding(torch.randn(2, 5, 8), lengths, 7.0)
    run("transformer_layer" + ("_qknorm" if qk else ""), layer, x, lambda x: layer(x, valid_mask(5, lengths)), 7.0,
        {"dim": 8, "heads": 2, "mlp_hidden": 16, "qk_norm": qk, "time": 5, "lengths": lengths})

# The skip stack alone, 4 layers (2 in, 2 out, no middle): the last-in-first-out pairing of the skips.
skip = SkipTransformer(8, 2, 16, 4)
x = fill_padding(torch.randn(2, 6, 8), [6, 4], -3.0)
run("transformer_skip4", skip, x, lambda x: skip(x, valid_mask(6, [6, 4])), -3.0,
    {"dim": 8, "heads": 2, "mlp_hidden": 16, "layers": 4, "time": 6, "lengths": [6, 4]})

# Encoder: in 7, d 8, 2 heads, MLP 16, 3 layers, T 13 with lengths [13, 9] -> 6 x [6, 4] -> 3 x [3, 2].
enc = Encoder(7, 8, 2, 16, 3, 4)
x = fill_padding(torch.randn(2, 13, 7), [13, 9], 5.0)
run("vae_encoder", enc, x, lambda x: enc(x, 13, [13, 9]), 5.0,
    {"in": 7, "d_model": 8, "heads": 2, "mlp_hidden": 16, "layers": 3, "max_latent_len": 4, "time": 13,
     "lengths": [13, 9]})

# Decoder: latent 6, d 8, out 7, 2 heads, MLP 16, 2 layers, target T 15 lengths [15, 10]
# -> half 7 x [7, 5] -> latent 3 x [3, 2] (odd lengths at both up stages).
dec = Decoder(6, 8, 7, 2, 16, 2, 4)
z = fill_padding(torch.randn(2, 3, 6), [3, 2], -4.0)
run("vae_decoder", dec, z, lambda z: dec(z, 15, [15, 10]), -4.0,
    {"latent": 6, "d_model": 8, "out": 7, "heads": 2, "mlp_hidden": 16, "layers": 2, "max_latent_len": 4,
     "time": 15, "lengths": [15, 10]})
