"""Parity fixtures for the latent branch and the coupling network (include/fcm/repr/gaussian.hpp,
coupling.hpp): torch ports in float64 of fcm::GaussianBranch (with the noise eps given) and of
fcm::ResidualMlpCoupling.
Regenerate: /usr/bin/python3 tests/parity/gen_repr.py
Tensors over time are [B, T, D] (read back as [B*T, D]); "lengths" gives the valid rows of each sample.
Gradients are of sum(z * dz) + kl_weight * kl (Gaussian) and sum(z * dz) (coupling), by torch's autograd."""
import torch

from fixture_io import grads_of, params_of, save_case

torch.manual_seed(7)
torch.set_default_dtype(torch.float64)


class GaussianBranch(torch.nn.Module):
    """mu, logvar = Linear heads; logvar clamped; z = mu + exp(logvar / 2) eps; KL to N(0, I) averaged over
    the valid rows x dim. Padded rows of mu, logvar and z are zero."""

    def __init__(self, d_in, dim, lo, hi):
        super().__init__()
        self.mu = torch.nn.Linear(d_in, dim)
        self.logvar = torch.nn.Linear(d_in, dim)
        self.lo, self.hi = lo, hi

    def forward(self, h, eps, mask):  # h [N, in], eps [N, dim], mask [N, 1]
        mu = self.mu(h) * mask
        logvar = torch.clamp(self.logvar(h), self.lo, self.hi) * mask
        z = (mu + torch.exp(0.5 * logvar) * eps) * mask
        kl_el = 0.5 * (mu ** 2 + torch.exp(logvar) - 1 - logvar) * mask
        kl = kl_el.sum() / (mask.sum() * mu.shape[1])
        return z, mu, logvar, kl


def padding_mask(B, T, lengths):
    return (torch.arange(T)[None, :] < torch.tensor(lengths)[:, None]).to(torch.float64).reshape(B * T, 1)


# ---- GaussianBranch: in 5, dim 4, B 2 x T 3 with lengths (3, 2), a narrow clamp that bites.
B, T, D_IN, DIM, LO, HI, KL_W = 2, 3, 5, 4, -1.5, 1.0, 0.3
lengths = [3, 2]
g = GaussianBranch(D_IN, DIM, LO, HI)
with torch.no_grad():
    for p in g.parameters():
        p.copy_(torch.randn_like(p) * 0.7)
h = (torch.randn(B * T, D_IN) * 1.5).requires_grad_(True)
eps = torch.randn(B * T, DIM)
mask = padding_mask(B, T, lengths)
z, mu, logvar, kl = g(h, eps, mask)
raw = g.logvar(h).detach()
assert ((raw < LO) | (raw > HI)).any() and ((raw > LO) & (raw < HI)).any()
dz = torch.randn_like(z)
((z * dz).sum() + KL_W * kl).backward()
save_case("repr_gaussian",
          {"h": h.reshape(B, T, D_IN), "eps": eps.reshape(B, T, DIM), "lengths": torch.tensor(lengths),
           "z": z.reshape(B, T, DIM), "mu": mu.reshape(B, T, DIM), "logvar": logvar.reshape(B, T, DIM),
           "kl": kl.reshape(1), "dz": dz.reshape(B, T, DIM), "dh": h.grad.reshape(B, T, D_IN),
           **params_of(g), **grads_of(g)},
          {"in": D_IN, "dim": DIM, "logvar_min": LO, "logvar_max": HI, "kl_weight": KL_W, "time": T})


# ---- ResidualMlpCoupling: token 3 + latent 4 = 7, hidden 6, 2 pre-norm residual MLP blocks (GELU tanh).
class Mlp(torch.nn.Module):
    def __init__(self, d, hidden):
        super().__init__()
        self.fc1 = torch.nn.Linear(d, hidden)
        self.act = torch.nn.GELU(approximate="tanh")
        self.fc2 = torch.nn.Linear(hidden, d)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


class Block(torch.nn.Module):
    def __init__(self, d, hidden):
        super().__init__()
        self.norm = torch.nn.LayerNorm(d)
        self.mlp = Mlp(d, hidden)


class ResidualMlpCoupling(torch.nn.Module):
    def __init__(self, dq, dc, hidden, blocks):
        super().__init__()
        self.blocks = torch.nn.ModuleList([Block(dq + dc, hidden) for _ in range(blocks)])

    def forward(self, z_q, z_c):
        x = torch.cat([z_q, z_c], dim=-1)
        for b in self.blocks:
            x = x + b.mlp(b.norm(x))
        return x


DQ, DC, HID, NB = 3, 4, 6, 2
c = ResidualMlpCoupling(DQ, DC, HID, NB)
with torch.no_grad():  # non-zero output layers (the library zero-initialises them), norm scales near 1
    for name, p in c.named_parameters():
        p.copy_(torch.randn_like(p) * 0.5 + (1.0 if name.endswith("norm.weight") else 0.0))
z_q = torch.randn(2, 3, DQ, requires_grad=True)
z_c = torch.randn(2, 3, DC, requires_grad=True)
zz = c(z_q, z_c)
dzz = torch.randn_like(zz)
(zz * dzz).sum().backward()
save_case("repr_coupling",
          {"z_q": z_q, "z_c": z_c, "z": zz, "dz": dzz, "dz_q": z_q.grad, "dz_c": z_c.grad,
           **params_of(c), **grads_of(c)},
          {"token_dim": DQ, "latent_dim": DC, "hidden": HID, "blocks": NB})
