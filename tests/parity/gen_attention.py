"""Parity fixtures for multi-head attention (self and cross, with key/query padding, with and without QK
RMSNorm) and for adaLN modulation (modulate, gate, AdaLnModulation).
Regenerate: /usr/bin/python3 tests/parity/gen_attention.py

The attention reference is a plain torch module (separate q/k/v/out Linear, per-head RMSNorm, key padding by
masked_fill(-inf), padded query rows set to 0). Before writing anything the script checks that module
against torch.nn.functional.multi_head_attention_forward with the same weights (packed for self attention,
separate projection weights for cross attention), on the real query rows, so the fixtures encode standard
attention and not just our reading of it."""
import math

import torch
import torch.nn.functional as F

from fixture_io import grads_of, params_of, save_case

torch.manual_seed(0)
torch.set_default_dtype(torch.float64)


class RMSNorm(torch.nn.Module):  # SD3's definition, as in gen_basic.py
    def __init__(self, dim, eps=1e-6):
        super().__init__()
        self.eps = eps
        self.weight = torch.nn.Parameter(torch.ones(dim))

    def forward(self, x):
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


class Attention(torch.nn.Module):
    def __init__(self, dim, heads, kv_dim=None, qk_norm=False, eps=1e-6, bias=True):
        super().__init__()
        kv_dim = kv_dim or dim
        self.heads, self.hd = heads, dim // heads
        self.q_proj = torch.nn.Linear(dim, dim, bias=bias)
        self.k_proj = torch.nn.Linear(kv_dim, dim, bias=bias)
        self.v_proj = torch.nn.Linear(kv_dim, dim, bias=bias)
        self.out_proj = torch.nn.Linear(dim, dim, bias=bias)
        self.qk_norm = qk_norm
        if qk_norm:  # one weight over head_dim shared by all heads
            self.q_norm = RMSNorm(self.hd, eps)
            self.k_norm = RMSNorm(self.hd, eps)

    def split(self, t):  # [B, T, dim] -> [B, H, T, hd]
        return t.view(t.shape[0], t.shape[1], self.heads, self.hd).transpose(1, 2)

    def forward(self, x, memory, qlen, klen):
        b, tq, dim = x.shape
        tk = memory.shape[1]
        q, k, v = self.split(self.q_proj(x)), self.split(self.k_proj(memory)), self.split(self.v_proj(memory))
        if self.qk_norm:
            q, k = self.q_norm(q), self.k_norm(k)
        s = q @ k.transpose(-2, -1) / math.sqrt(self.hd)
        key_pad = torch.arange(tk)[None, :] >= klen[:, None]  # [B, Tk], True = padding
        s = s.masked_fill(key_pad[:, None, None, :], float("-inf"))
        o = (s.softmax(-1) @ v).transpose(1, 2).reshape(b, tq, dim)
        y = self.out_proj(o)
        query_real = torch.arange(tq)[None, :] < qlen[:, None]
        return torch.where(query_real[..., None], y, torch.zeros_like(y))


def randomize(module):
    for name, p in module.named_parameters():  # norm scales near 1, everything else clearly non-zero
        with torch.no_grad():
            p.copy_(torch.randn_like(p) * 0.5 + (1.0 if "norm" in name else 0.0))


def check_against_torch_mha(self_attention):
    """Our module without QK norm equals torch's multi-head attention on every real query row."""
    dim, heads, b, tq = 8, 2, 2, 5
    tk, kv_dim = (5, 8) if self_attention else (4, 6)
    m = Attention(dim, heads, kv_dim)
    randomize(m)
    x = torch.randn(b, tq, dim)
    memory = x if self_attention else torch.randn(b, tk, kv_dim)
    qlen, klen = torch.tensor([3, 5]), (torch.tensor([3, 5]) if self_attention else torch.tensor([4, 2]))
    ours = m(x, memory, qlen, klen)
    key_pad = torch.arange(tk)[None, :] >= klen[:, None]
    common = dict(embed_dim_to_check=dim, num_heads=heads, bias_k=None, bias_v=None, add_zero_attn=False,
                  dropout_p=0.0, out_proj_weight=m.out_proj.weight, out_proj_bias=m.out_proj.bias, training=False,
                  key_padding_mask=key_pad, need_weights=False,
                  in_proj_bias=torch.cat([m.q_proj.bias, m.k_proj.bias, m.v_proj.bias]))
    q_t, m_t = x.transpose(0, 1), memory.transpose(0, 1)  # functional MHA wants [T, B, E]
    if self_attention:
        ref, _ = F.multi_head_attention_forward(
            q_t, q_t, q_t, in_proj_weight=torch.cat([m.q_proj.weight, m.k_proj.weight, m.v_proj.weight]), **common)
    else:
        ref, _ = F.multi_head_attention_forward(
            q_t, m_t, m_t, in_proj_weight=None, use_separate_proj_weight=True, q_proj_weight=m.q_proj.weight,
            k_proj_weight=m.k_proj.weight, v_proj_weight=m.v_proj.weight, **common)
    ref = ref.transpose(0, 1)
    for i in range(b):
        n = int(qlen[i])
        err = (ours[i, :n] - ref[i, :n]).abs().max().item()
        assert err < 1e-12, f"own attention differs from torch MHA by {err} (self={self_attention})"


def attention_case(name, dim, heads, kv_dim, qk_norm, tq, tk, qlen, klen, self_attention):
    m = Attention(dim, heads, kv_dim, qk_norm)
    randomize(m)
    qlen, klen = torch.tensor(qlen), torch.tensor(klen)
    x = torch.randn(len(qlen), tq, dim, requires_grad=True)
    tensors = {"x": x, "qlen": qlen}
    if self_attention:
        y = m(x, x, qlen, qlen)
    else:
        memory = torch.randn(len(klen), tk, kv_dim, requires_grad=True)
        y = m(x, memory, qlen, klen)
        tensors.update(memory=memory, klen=klen)
    dy = torch.randn_like(y)  # also non-zero on padded rows: the layer must ignore it there
    (y * dy).sum().backward()
    tensors.update(y=y, dy=dy, dx=x.grad, **params_of(m), **grads_of(m))
    if not self_attention:
        tensors["dmemory"] = memory.grad
    save_case(name, tensors, {"dim": dim, "heads": heads, "kv_dim": kv_dim, "qk_norm": qk_norm,
                              "self_attention": self_attention})


class AdaLnModulation(torch.nn.Module):  # DiT's nn.Sequential(SiLU(), Linear(cond, chunks*dim)), renamed
    def __init__(self, cond_dim, dim, chunks):
        super().__init__()
        self.act = torch.nn.SiLU()
        self.linear = torch.nn.Linear(cond_dim, chunks * dim)

    def forward(self, c):
        return self.linear(self.act(c))


def modulation_cases():
    b, t, d = 2, 3, 4
    # DiT's modulate: x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)
    x = torch.randn(b, t, d, requires_grad=True)
    shift = torch.randn(b, d, requires_grad=True)
    scale = torch.randn(b, d, requires_grad=True)
    y = x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)
    dy = torch.randn_like(y)
    (y * dy).sum().backward()
    save_case("modulation_modulate", {"x": x, "shift": shift, "scale": scale, "y": y, "dy": dy, "dx": x.grad,
                                      "dshift": shift.grad, "dscale": scale.grad}, {"time": t})

    x = torch.randn(b, t, d, requires_grad=True)
    g = torch.randn(b, d, requires_grad=True)
    y = g.unsqueeze(1) * x
    dy = torch.randn_like(y)
    (y * dy).sum().backward()
    save_case("modulation_gate", {"x": x, "g": g, "y": y, "dy": dy, "dx": x.grad, "dg": g.grad}, {"time": t})

    m = AdaLnModulation(5, d, 3)
    randomize(m)  # adaLN-Zero starts at zero; non-zero weights make the parity meaningful
    c = (torch.randn(b, 5) * 2).requires_grad_(True)
    y = m(c)
    dy = torch.randn_like(y)
    (y * dy).sum().backward()
    save_case("modulation_adaln", {"x": c, "y": y, "dy": dy, "dx": c.grad, **params_of(m), **grads_of(m)},
              {"cond_dim": 5, "dim": d, "chunks": 3})


check_against_torch_mha(self_attention=True)
check_against_torch_mha(self_attention=False)
attention_case("attention_self", 8, 2, 8, False, 5, 5, [3, 5], [3, 5], True)
attention_case("attention_self_qknorm", 8, 2, 8, True, 5, 5, [5, 2], [5, 2], True)
attention_case("attention_cross_qknorm", 8, 2, 6, True, 4, 5, [4, 2], [3, 5], False)
attention_case("attention_cross", 8, 2, 6, False, 4, 5, [3, 4], [5, 2], False)
modulation_cases()
