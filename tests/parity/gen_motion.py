"""Parity fixtures for the differentiable HumanML3D features -> joints map (fcm::motion::FeaturesToJoints).
Regenerate: /usr/bin/python3 tests/parity/gen_motion.py

recover_from_ric is written here in torch, float64, from the definition in shared/golden/humanml3d/README.md
("recover_from_ric"): yaw quaternions q[t] = (cos th, 0, sin th, 0) with th the cumulative sum of dim 0 over
the previous frames, the root xz integrated from dims 1:3 rotated by q[t]^-1, y from dim 3, and joints 1..21
from the ric block rotated by q[t]^-1 plus the root xz. Autograd gives the input gradient of sum(y * dy).
Batches are padded: each sample runs alone on its valid rows; padded output rows are 0 and get no gradient.
"""
import torch

from fixture_io import save_case

torch.manual_seed(0)
torch.set_default_dtype(torch.float64)


def qrot(q, v):
    """rot(q, v) = v + 2 (w (u x v) + u x (u x v)), q = (w, u), broadcasting over leading dims."""
    u = q[..., 1:]
    uv = torch.cross(u, v, dim=-1)
    uuv = torch.cross(u, uv, dim=-1)
    return v + 2 * (q[..., :1] * uv + uuv)


def recover_from_ric(x):
    """x [N, 263] -> joints [N, 66]."""
    n = x.shape[0]
    theta = torch.cat([x.new_zeros(1), torch.cumsum(x[:-1, 0], dim=0)])
    zero = torch.zeros_like(theta)
    qinv = torch.stack([torch.cos(theta), zero, -torch.sin(theta), zero], dim=-1)  # conjugate of q
    step = torch.stack([x[:-1, 1], torch.zeros(n - 1), x[:-1, 2]], dim=-1)
    step = torch.cat([x.new_zeros(1, 3), step], dim=0)  # r[0] = 0
    r = torch.cumsum(qrot(qinv, step), dim=0)
    root = torch.stack([r[:, 0], x[:, 3], r[:, 2]], dim=-1)
    ric = x[:, 4:67].reshape(n, 21, 3)
    joints = qrot(qinv[:, None, :].expand(n, 21, 4), ric)
    joints = joints + torch.stack([r[:, 0], zero, r[:, 2]], dim=-1)[:, None, :]
    return torch.cat([root[:, None, :], joints], dim=1).reshape(n, 66)


def random_features(rows, yaw_scale=0.3, scale=0.8):
    x = torch.randn(rows, 263) * scale
    x[:, 0] = torch.randn(rows) * yaw_scale  # half-angle yaw steps of moderate size (up to ~1 rad)
    return x


def run(name, time, lengths):
    x = random_features(len(lengths) * time).requires_grad_(True)
    parts = []
    for b, length in enumerate(lengths):
        rows = x[b * time:b * time + length]
        parts.append(recover_from_ric(rows) if length > 0 else x.new_zeros(0, 66))
        parts.append(x.new_zeros(time - length, 66))
    y = torch.cat(parts, dim=0)
    dy = torch.randn_like(y)
    (y * dy).sum().backward()
    save_case(name, {"x": x, "y": y, "dy": dy, "dx": x.grad, "lengths": torch.tensor(lengths, dtype=torch.int64)},
              {"time": time, "lengths": lengths})


run("motion_recover_single", 9, [9])
run("motion_recover_batch", 6, [6, 4, 1])
