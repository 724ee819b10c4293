"""Parity fixtures for the flow head (include/fcm/flow/blocks.hpp, transformer.hpp): torch ports in float64 of
OrbitBlock, NovaBlock and FlowTransformer with either block, written from docs/flow.md's equations.
Regenerate: /usr/bin/python3 tests/parity/gen_flow.py

Every parameter gets a random non-zero value (the adaLN-Zero / zero-init start would make most gradients
trivially zero), padded rows of the inputs hold random junk, and the upstream gradient is non-zero on padded
rows too (the C++ layers must ignore it there). Tensors over time are [B, T, D] (read back as [B*T, D]);
"lengths" / "text_lengths" give the valid rows of each sample."""
import math

import torch
import torch.nn.functional as F

from fixture_io import grads_of, params_of, save_case

torch.manual_seed(2604)
torch.set_default_dtype(torch.float64)

NORM_EPS = 1e-6   # every LayerNorm of the head
QK_EPS = 1e-6     # RMSNorm on q and k
POOL_EPS = 1e-6   # masked mean pool


def valid_mask(T, lengths):  # [B, T] bool, True = real row
    return torch.arange(T)[None, :] < torch.tensor(lengths)[:, None]


def layer_norm(x):  # LayerNorm without affine parameters
    return F.layer_norm(x, (x.shape[-1],), eps=NORM_EPS)


def modulate(x, shift, scale):  # x [B, T, D], shift/scale [B, D]
    return x * (1 + scale[:, None, :]) + shift[:, None, :]


class RMSNorm(torch.nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.ones(dim))

    def forward(self, x):
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + QK_EPS) * self.weight


class Attention(torch.nn.Module):
    """Multi-head attention with separate projections, optional per-head QK RMSNorm, key padding; padded
    query rows output 0. Every sample here has at least one valid key."""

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

    def split(self, t):  # [B, T, dim] -> [B, H, T, hd]
        return t.view(t.shape[0], t.shape[1], self.heads, self.hd).transpose(1, 2)

    def forward(self, x, memory, qvalid, kvalid):
        b, tq, dim = x.shape
        q, k, v = self.split(self.q_proj(x)), self.split(self.k_proj(memory)), self.split(self.v_proj(memory))
        if self.qk_norm:
            q, k = self.q_norm(q), self.k_norm(k)
        s = q @ k.transpose(-2, -1) / math.sqrt(self.hd)
        s = s.masked_fill(~kvalid[:, None, None, :], float("-inf"))
        o = (s.softmax(-1) @ v).transpose(1, 2).reshape(b, tq, dim)
        return self.out_proj(o) * qvalid[..., None]


class Mlp(torch.nn.Module):
    def __init__(self, dim, hidden):
        super().__init__()
        self.fc1 = torch.nn.Linear(dim, hidden)
        self.fc2 = torch.nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class AdaLn(torch.nn.Module):  # Linear(SiLU(c)) -> chunks
    def __init__(self, dim, chunks):
        super().__init__()
        self.chunks = chunks
        self.linear = torch.nn.Linear(dim, chunks * dim)

    def forward(self, c):
        return self.linear(F.silu(c)).chunk(self.chunks, dim=1)


class OrbitBlock(torch.nn.Module):
    def __init__(self, dim, heads, hidden, qk_norm=True):
        super().__init__()
        self.adaln = AdaLn(dim, 9)
        self.self_attn = Attention(dim, heads, qk_norm)
        self.cross_attn = Attention(dim, heads, qk_norm)
        self.mlp = Mlp(dim, hidden)

    def forward(self, x, c, memory, xvalid, tvalid):
        m = self.adaln(c)
        a = modulate(layer_norm(x), m[0], m[1])
        h = x + m[2][:, None, :] * self.self_attn(a, a, xvalid, xvalid)
        h = h + m[5][:, None, :] * self.cross_attn(modulate(layer_norm(h), m[3], m[4]), memory, xvalid, tvalid)
        h = h + m[8][:, None, :] * self.mlp(modulate(layer_norm(h), m[6], m[7]))
        return h * xvalid[..., None]


class NovaBlock(torch.nn.Module):
    def __init__(self, dim, heads, hidden, qk_norm=False):
        super().__init__()
        self.norm1 = torch.nn.LayerNorm(dim, eps=NORM_EPS)
        self.self_attn = Attention(dim, heads, qk_norm)
        self.adaln = AdaLn(dim, 2)
        self.cross_attn = Attention(dim, heads, qk_norm)
        self.gate = torch.nn.Parameter(torch.zeros(dim))
        self.norm3 = torch.nn.LayerNorm(dim, eps=NORM_EPS)
        self.mlp = Mlp(dim, hidden)

    def forward(self, x, c, memory, xvalid, tvalid):
        a = self.norm1(x)
        h = x + self.self_attn(a, a, xvalid, xvalid)
        shift, scale = self.adaln(c)
        h = h + self.gate * self.cross_attn(modulate(layer_norm(h), shift, scale), memory, xvalid, tvalid)
        h = h + self.mlp(self.norm3(h))
        return h * xvalid[..., None]


def timestep_features(t, dim, max_period, time_scale):  # t [B, 1] -> [B, dim], cosines first
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float64) / half)
    a = time_scale * t * freqs[None, :]
    out = torch.cat([torch.cos(a), torch.sin(a)], dim=1)
    if dim % 2:
        out = torch.cat([out, torch.zeros(t.shape[0], 1)], dim=1)
    return out


class TimeEmbedding(torch.nn.Module):
    def __init__(self, dim, max_period, time_scale):
        super().__init__()
        self.dim, self.max_period, self.time_scale = dim, max_period, time_scale
        self.fc1 = torch.nn.Linear(dim, 4 * dim)
        self.fc2 = torch.nn.Linear(4 * dim, dim)

    def forward(self, t):
        return self.fc2(F.silu(self.fc1(timestep_features(t, self.dim, self.max_period, self.time_scale))))


class Summary(torch.nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.fc1 = torch.nn.Linear(dim, dim)
        self.fc2 = torch.nn.Linear(dim, dim)

    def forward(self, x):
        return self.fc2(F.silu(self.fc1(x)))


class TextConditioner(torch.nn.Module):
    def __init__(self, text_dim, dim, gate_init):
        super().__init__()
        self.proj = torch.nn.Linear(text_dim, dim)
        self.norm = torch.nn.LayerNorm(dim, eps=NORM_EPS)
        self.summary = Summary(dim)
        self.gate = torch.nn.Parameter(torch.full((1,), gate_init))

    def forward(self, text, tvalid):  # -> memory [B, L, d], pooled [B, d]
        m = tvalid[..., None].to(text.dtype)
        memory = self.norm(self.proj(text)) * m
        mean = (memory * m).sum(1) / (m.sum(1) + POOL_EPS)
        return memory, self.gate * self.summary(mean)


class PosEmbed(torch.nn.Module):
    def __init__(self, max_len, dim):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(max_len, dim))


class Final(torch.nn.Module):
    def __init__(self, dim, latent):
        super().__init__()
        self.adaln = AdaLn(dim, 2)
        self.proj = torch.nn.Linear(dim, latent)


class FlowTransformer(torch.nn.Module):
    def __init__(self, block, latent, dim, depth, heads, mlp_ratio, text_dim, max_len, max_period, time_scale):
        super().__init__()
        self.input_proj = torch.nn.Linear(latent, dim)
        self.pos_embed = PosEmbed(max_len, dim)
        self.time_embed = TimeEmbedding(dim, max_period, time_scale)
        self.text = TextConditioner(text_dim, dim, 0.02)
        self.blocks = torch.nn.ModuleList([block(dim, heads, mlp_ratio * dim) for _ in range(depth)])
        self.final = Final(dim, latent)

    def forward(self, z, t, text, xvalid, tvalid):
        n = z.shape[1]
        h = (self.input_proj(z) + self.pos_embed.weight[:n][None]) * xvalid[..., None]
        memory, pooled = self.text(text, tvalid)
        c = self.time_embed(t) + pooled
        for blk in self.blocks:
            h = blk(h, c, memory, xvalid, tvalid)
        shift, scale = self.final.adaln(c)
        return self.final.proj(modulate(layer_norm(h), shift, scale)) * xvalid[..., None]


def randomize(module):
    """Weights ~ N(0, 0.8^2 / fan_in), biases and gates ~ N(0, 0.3^2), norm scales ~ 1 + N(0, 0.2^2)."""
    with torch.no_grad():
        for name, p in module.named_parameters():
            if p.dim() == 2:
                p.copy_(torch.randn_like(p) * 0.8 / math.sqrt(p.shape[1]))
            elif "norm" in name and name.endswith("weight"):
                p.copy_(1 + 0.2 * torch.randn_like(p))
            else:
                p.copy_(0.3 * torch.randn_like(p))


def block_case(name, cls, dim, heads, hidden, lengths, text_lengths, n, L):
    blk = cls(dim, heads, hidden)
    randomize(blk)
    B = len(lengths)
    x = torch.randn(B, n, dim, requires_grad=True)  # padded rows: junk the block must ignore
    c = torch.randn(B, dim, requires_grad=True)
    memory = torch.randn(B, L, dim, requires_grad=True)
    y = blk(x, c, memory, valid_mask(n, lengths), valid_mask(L, text_lengths))
    dy = torch.randn_like(y)
    (y * dy).sum().backward()
    save_case(name, {"x": x, "c": c, "memory": memory, "lengths": torch.tensor(lengths),
                     "text_lengths": torch.tensor(text_lengths), "y": y, "dy": dy, "dx": x.grad, "dc": c.grad,
                     "dmemory": memory.grad, **params_of(blk), **grads_of(blk)},
              {"dim": dim, "heads": heads, "mlp_hidden": hidden})


def flow_case(name, cls):
    cfg = dict(latent=6, dim=16, depth=2, heads=2, mlp_ratio=4, text_dim=5, max_len=8, max_period=10000.0,
               time_scale=1000.0)
    net = FlowTransformer(cls, **cfg)
    randomize(net)
    lengths, text_lengths, n, L = [5, 3, 4], [4, 2, 3], 5, 4
    B = len(lengths)
    z = torch.randn(B, n, cfg["latent"], requires_grad=True)
    t = torch.tensor([[0.13], [0.71], [0.42]])
    text = torch.randn(B, L, cfg["text_dim"], requires_grad=True)
    v = net(z, t, text, valid_mask(n, lengths), valid_mask(L, text_lengths))
    dv = torch.randn_like(v)
    (v * dv).sum().backward()
    save_case(name, {"z": z, "t": t, "text": text, "lengths": torch.tensor(lengths),
                     "text_lengths": torch.tensor(text_lengths), "v": v, "dv": dv, "dz": z.grad, "dtext": text.grad,
                     **params_of(net), **grads_of(net)}, cfg)


block_case("flow_orbit_block", OrbitBlock, 8, 2, 16, [4, 2, 3], [3, 1, 2], 4, 3)
block_case("flow_nova_block", NovaBlock, 8, 2, 16, [4, 2, 3], [3, 1, 2], 4, 3)
flow_case("flow_transformer_orbit", OrbitBlock)
flow_case("flow_transformer_nova", NovaBlock)
