"""Parity fixtures for the sequence layers: Embedding, learned positional embedding, DiT timestep features,
Conv1d and time resampling (area / linear interpolation).
Regenerate: /usr/bin/python3 tests/parity/gen_sequence.py
Tensors over time are written in the library's layout [B, T, C] (read back as [B*T, C]); torch's Conv1d and
F.interpolate take [B, C, T], so the generator transposes on the way in and out. Every gradient is of
sum(y * dy), computed in float64 by torch's own modules and autograd."""
import math

import torch
import torch.nn.functional as F

from fixture_io import grads_of, params_of, save_case

torch.manual_seed(0)
torch.set_default_dtype(torch.float64)


def randomise(module):
    """Non-trivial parameter values, so a transposed weight or a lost bias shows."""
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn_like(p) * 0.5)


def backward_with_random_dy(y):
    dy = torch.randn_like(y)
    (y * dy).sum().backward()
    return dy


# --- Embedding: repeated ids, so rows of the weight gradient must add up.
emb = torch.nn.Embedding(11, 6)
ids = torch.tensor([3, 0, 10, 3, 7, 3, 0, 5])
y = emb(ids)
dy = backward_with_random_dy(y)
save_case("embedding_repeated_ids", {"ids": ids, "y": y, "dy": dy, **params_of(emb), **grads_of(emb)}, {"vocab": 11, "dim": 6})


# --- Learned positional embedding: x + weight[:T], broadcast over the batch.
class PositionalEmbedding(torch.nn.Module):
    def __init__(self, max_len, dim):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.randn(max_len, dim) * 0.5)

    def forward(self, x):  # [B, T, D]
        return x + self.weight[: x.shape[1]]


pos = PositionalEmbedding(9, 5)
x = torch.randn(3, 7, 5, requires_grad=True)
y = pos(x)
dy = backward_with_random_dy(y)
save_case("posemb_add", {"x": x, "y": y, "dy": dy, "dx": x.grad, **params_of(pos), **grads_of(pos)},
          {"max_len": 9, "dim": 5, "batch": 3, "time": 7})


# --- DiT's TimestepEmbedder.timestep_embedding, applied to time_scale * t.
def timestep_embedding(t, dim, max_period=10000):
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(0, half, dtype=t.dtype) / half)
    args = t[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb


def timestep_case(name, t, dim, time_scale, max_period=10000.0):
    # t is rounded to float32 first so the float run starts from the same t: the test then measures the
    # layer's arithmetic, not the (unavoidable) rounding of the input.
    t = t.float().double().requires_grad_(True)
    y = timestep_embedding(t * time_scale, dim, max_period)
    dy = backward_with_random_dy(y)
    save_case(name, {"t": t[:, None], "y": y, "dy": dy, "dt": t.grad[:, None]},
              {"dim": dim, "time_scale": time_scale, "max_period": max_period})


timestep_case("timestep_even", torch.rand(5), 8, 1000.0)
timestep_case("timestep_odd", torch.rand(4), 7, 1000.0)
timestep_case("timestep_unscaled", torch.randn(4) * 3, 6, 1.0, 100.0)


# --- Conv1d, zero padding on both sides.
def conv1d_case(name, batch, time, cin, cout, kernel, stride=1, dilation=1, padding=0, bias=True, lengths=None):
    conv = torch.nn.Conv1d(cin, cout, kernel, stride=stride, padding=padding, dilation=dilation, bias=bias)
    randomise(conv)
    x = torch.randn(batch, time, cin, requires_grad=True)  # library layout
    meta = {"in": cin, "out": cout, "kernel": kernel, "stride": stride, "dilation": dilation, "padding": padding,
            "bias": bias}
    if lengths is None:
        y = conv(x.transpose(1, 2)).transpose(1, 2)  # [B, T_out, out]
        dy = backward_with_random_dy(y)
    else:
        # A padded batch means: each sample convolved alone over its own length; rows past its output
        # length are zero. dy is random everywhere, so a layer that lets padded rows through would differ.
        tout = (time + 2 * padding - dilation * (kernel - 1) - 1) // stride + 1
        ys = []
        for b, n in enumerate(lengths):
            yb = conv(x[b : b + 1, :n].transpose(1, 2)).transpose(1, 2)[0]
            ys.append(torch.cat([yb, torch.zeros(tout - yb.shape[0], cout)], 0))
        y = torch.stack(ys)
        dy = backward_with_random_dy(y)
        meta["lengths"] = list(lengths)
    tensors = {"x": x, "y": y, "dy": dy, "dx": x.grad, **params_of(conv), **grads_of(conv)}
    if lengths is not None:
        tensors["lengths"] = torch.tensor(lengths)
    save_case(name, tensors, meta)


conv1d_case("conv1d_basic", 2, 6, 3, 4, 3, padding=1)
conv1d_case("conv1d_stride2", 2, 9, 4, 5, 4, stride=2, padding=1)
conv1d_case("conv1d_dilation2_nobias", 3, 8, 3, 2, 3, dilation=2, padding=2, bias=False)
conv1d_case("conv1d_padded", 3, 8, 3, 4, 3, stride=2, padding=1, lengths=[8, 5, 1])


# --- Time resampling: F.interpolate along T.
def resample_case(mode, batch, t_in, t_out, dim=3):
    x = torch.randn(batch, t_in, dim, requires_grad=True)
    kwargs = {"align_corners": False} if mode == "linear" else {}
    y = F.interpolate(x.transpose(1, 2), size=t_out, mode=mode, **kwargs).transpose(1, 2)
    dy = backward_with_random_dy(y)
    save_case(f"resample_{mode}_{t_in}_{t_out}", {"x": x, "y": y, "dy": dy, "dx": x.grad},
              {"mode": mode, "in_length": t_in, "out_length": t_out})


for t_in, t_out in [(49, 13), (12, 4), (10, 3), (7, 10), (5, 5)]:
    resample_case("area", 2, t_in, t_out)
for t_in, t_out in [(7, 49), (13, 49), (4, 12), (10, 7), (49, 13)]:
    resample_case("linear", 2, t_in, t_out)


# --- Masked temporal mean pooling, the paper's eq. (27): sum_t M_t F_t / (sum_t M_t + eps).
def pool_case(name, time, lengths, dim=5, eps=1e-6):
    x = torch.randn(len(lengths), time, dim, requires_grad=True)
    mask = (torch.arange(time)[None, :] < torch.tensor(lengths)[:, None]).to(x.dtype)
    y = (mask[..., None] * x).sum(1) / (mask.sum(1, keepdim=True) + eps)
    dy = backward_with_random_dy(y)
    save_case(name, {"x": x, "lengths": torch.tensor(lengths), "y": y, "dy": dy, "dx": x.grad}, {"eps": eps})


pool_case("pool_masked_mean", 6, [6, 3, 1])
