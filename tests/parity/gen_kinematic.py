"""Parity fixtures for the stage-1/2 kinematic losses (fcm::KinematicLoss, include/fcm/repr/kinematic_loss.hpp).
Regenerate: /usr/bin/python3 tests/parity/gen_kinematic.py

The whole loss in torch, float64, differentiated by autograd. Per sample b (its valid rows only):
  X = pred_n * std + mean (denormalise), J = recover_from_ric(X) [len, 22, 3] (metres);
  rec    = sum over valid rows of (pred_n - target_n)^2 (or smooth L1) / (valid rows * 263)
  fk     = sum (J_p - J_t)^2 / (valid rows * 66)
  vel/acc/jerk = sum (diff_k(J_p) - diff_k(J_t))^2 / (sum_b max(len_b - k, 0) * 66), diff_k = torch.diff(n=k)
             along time within the sample; 0 when no sample has k + 1 frames
  global = sum (root_p - root_t)^2 over x, z (or x, y, z) / (valid rows * 2 or 3)
  total  = sum of weight * term; dpred = d total / d pred_n.
recover_from_ric is ported from shared/golden/humanml3d/README.md ("recover_from_ric"), the same definition
as tests/parity/gen_motion.py; that script runs its cases at import time (it writes fixtures), so it is not
imported here and the port is repeated.
"""
import torch
import torch.nn.functional as F

from fixture_io import save_case

torch.manual_seed(7)
torch.set_default_dtype(torch.float64)


def qrot(q, v):
    """rot(q, v) = v + 2 (w (u x v) + u x (u x v)), q = (w, u)."""
    u = q[..., 1:]
    uv = torch.cross(u, v, dim=-1)
    return v + 2 * (q[..., :1] * uv + torch.cross(u, uv, dim=-1))


def recover_from_ric(x):
    """x [N, 263] (denormalised) -> joints [N, 22, 3]."""
    n = x.shape[0]
    theta = torch.cat([x.new_zeros(1), torch.cumsum(x[:-1, 0], dim=0)])
    zero = torch.zeros_like(theta)
    qinv = torch.stack([torch.cos(theta), zero, -torch.sin(theta), zero], dim=-1)
    step = torch.stack([x[:-1, 1], x.new_zeros(n - 1), x[:-1, 2]], dim=-1)
    r = torch.cumsum(qrot(qinv, torch.cat([x.new_zeros(1, 3), step], dim=0)), dim=0)
    root = torch.stack([r[:, 0], x[:, 3], r[:, 2]], dim=-1)
    joints = qrot(qinv[:, None, :].expand(n, 21, 4), x[:, 4:67].reshape(n, 21, 3))
    joints = joints + torch.stack([r[:, 0], zero, r[:, 2]], dim=-1)[:, None, :]
    return torch.cat([root[:, None, :], joints], dim=1)


def kinematic_loss(pred, target, mean, std, time, lengths, w, smooth_l1, beta, height):
    rec_sum = fk_sum = glob_sum = 0.0
    d_sum = [0.0, 0.0, 0.0, 0.0]
    d_cnt = [0, 0, 0, 0]
    valid = sum(lengths)
    gcols = [0, 1, 2] if height else [0, 2]
    for b, length in enumerate(lengths):
        if length == 0:
            continue
        p, t = pred[b * time:b * time + length], target[b * time:b * time + length]
        if smooth_l1:
            rec_sum = rec_sum + F.smooth_l1_loss(p, t, beta=beta, reduction="sum")
        else:
            rec_sum = rec_sum + ((p - t) ** 2).sum()
        jp, jt = recover_from_ric(p * std + mean), recover_from_ric(t * std + mean)
        fk_sum = fk_sum + ((jp - jt) ** 2).sum()
        glob_sum = glob_sum + ((jp[:, 0, gcols] - jt[:, 0, gcols]) ** 2).sum()
        for k in (1, 2, 3):
            if length > k:
                d_sum[k] = d_sum[k] + ((torch.diff(jp, n=k, dim=0) - torch.diff(jt, n=k, dim=0)) ** 2).sum()
                d_cnt[k] += (length - k) * 66
    terms = {
        "rec": rec_sum / (valid * 263),
        "fk": fk_sum / (valid * 66),
        "vel": d_sum[1] / d_cnt[1] if d_cnt[1] else pred.new_zeros(()),
        "acc": d_sum[2] / d_cnt[2] if d_cnt[2] else pred.new_zeros(()),
        "jerk": d_sum[3] / d_cnt[3] if d_cnt[3] else pred.new_zeros(()),
        "global": glob_sum / (valid * len(gcols)),
    }
    total = sum(w[k] * terms[k] for k in ("rec", "fk", "vel", "acc", "jerk", "global"))
    return total, terms


def run(name, time, lengths, w, smooth_l1=False, beta=1.0, height=False, noise=0.5):
    rows = time * len(lengths)
    mean = torch.randn(263) * 0.3
    std = torch.rand(263) * 0.5 + 0.1
    std[0] = 0.15  # half-angle yaw steps of moderate size
    target = torch.randn(rows, 263)
    pred = (target + noise * torch.randn(rows, 263)).requires_grad_(True)
    total, terms = kinematic_loss(pred, target, mean, std, time, lengths, w, smooth_l1, beta, height)
    total.backward()
    # config: weights rec, fk, vel, acc, jerk, global, then smooth_l1 (0/1), beta, global_height (0/1)
    config = torch.tensor([w["rec"], w["fk"], w["vel"], w["acc"], w["jerk"], w["global"],
                           1.0 if smooth_l1 else 0.0, beta, 1.0 if height else 0.0])
    out = {"pred": pred, "target": target, "mean": mean, "std": std, "config": config,
           "lengths": torch.tensor(lengths, dtype=torch.int64), "total": total.reshape(1), "dpred": pred.grad}
    for k, v in terms.items():
        out["term." + k] = torch.as_tensor(v).reshape(1)
    save_case(name, out, {"time": time, "lengths": lengths})


STAGE1 = {"rec": 1.0, "fk": 0.5, "vel": 0.0, "acc": 0.0, "jerk": 0.0, "global": 0.0}
STAGE2 = {"rec": 1.0, "fk": 0.1, "vel": 0.2, "acc": 0.05, "jerk": 0.01, "global": 1.0}
run("kinematic_stage1", 5, [5, 3], STAGE1)
run("kinematic_stage2", 5, [5, 3, 1], STAGE2)
run("kinematic_smoothl1_xyz", 5, [5, 4],
    {"rec": 0.7, "fk": 0.3, "vel": 0.6, "acc": 0.4, "jerk": 0.2, "global": 1.5}, smooth_l1=True, beta=0.4,
    height=True)
