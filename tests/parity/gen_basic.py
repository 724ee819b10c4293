"""Parity fixtures for the basic layers: Linear, LayerNorm, RMSNorm, GELU, SiLU, MLP.
Regenerate: /usr/bin/python3 tests/parity/gen_basic.py
Each case holds the input, every parameter, the output, a random upstream gradient dy, the input gradient
and every parameter gradient of sum(y * dy), all computed in float64 by PyTorch's own modules."""
import torch

from fixture_io import grads_of, params_of, save_case

torch.manual_seed(0)
torch.set_default_dtype(torch.float64)


def run(name, module, x, meta=None, prefix=""):
    for pname, p in module.named_parameters():  # non-trivial values, so a transposed weight or a lost bias shows
        with torch.no_grad():  # norm scales stay near 1
            p.copy_(torch.randn_like(p) * 0.5 + (1.0 if p.dim() == 1 and pname.endswith("weight") else 0.0))
    x = x.clone().requires_grad_(True)
    y = module(x)
    dy = torch.randn_like(y)
    (y * dy).sum().backward()
    save_case(name, {"x": x, "y": y, "dy": dy, "dx": x.grad, **params_of(module, prefix), **grads_of(module, prefix)},
              meta)


class RMSNorm(torch.nn.Module):  # torch 1.13 has no nn.RMSNorm; this is SD3's definition
    def __init__(self, dim, eps=1e-6):
        super().__init__()
        self.eps = eps
        self.weight = torch.nn.Parameter(torch.ones(dim))

    def forward(self, x):
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


class Mlp(torch.nn.Module):
    def __init__(self, d, h, o, approximate):
        super().__init__()
        self.fc1 = torch.nn.Linear(d, h)
        self.act = torch.nn.GELU(approximate=approximate)
        self.fc2 = torch.nn.Linear(h, o)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


run("linear", torch.nn.Linear(12, 7), torch.randn(2, 5, 12), {"in": 12, "out": 7})
run("linear_nobias", torch.nn.Linear(12, 7, bias=False), torch.randn(9, 12), {"in": 12, "out": 7})
run("layernorm", torch.nn.LayerNorm(10), torch.randn(6, 10) * 3 + 1, {"dim": 10})
run("layernorm_noaffine", torch.nn.LayerNorm(10, elementwise_affine=False), torch.randn(6, 10), {"dim": 10})
run("rmsnorm", RMSNorm(8), torch.randn(6, 8) * 2, {"dim": 8})
run("gelu_erf", torch.nn.GELU(approximate="none"), torch.randn(4, 9) * 2)
run("gelu_tanh", torch.nn.GELU(approximate="tanh"), torch.randn(4, 9) * 2)
run("silu", torch.nn.SiLU(), torch.randn(4, 9) * 2)
run("mlp", Mlp(8, 32, 8, "tanh"), torch.randn(3, 4, 8), {"in": 8, "hidden": 32, "out": 8})


# Dropout: torch's RNG cannot be reproduced, so the fixture records torch's output and the C++ test checks the
# convention: surviving elements are x / (1 - p), and backward through that same mask gives torch's dx.
x = torch.randn(8, 16, requires_grad=True)
y = torch.nn.functional.dropout(x, p=0.25, training=True)
dy = torch.randn_like(y)
(y * dy).sum().backward()
save_case("dropout", {"x": x, "y": y, "dy": dy, "dx": x.grad}, {"p": 0.25})
