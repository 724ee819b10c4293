"""Parity fixtures for the token branch (fcm::MultiScaleRvq, include/fcm/repr/quantizer.hpp): a torch port of
MoMask++'s HR quantiser forward in eval mode (argmin, no Gumbel) with a given shared codebook, and one EMA
codebook step of MoMask's QuantizeEMAReset formula (data chosen so that no code is dead).
Regenerate: /usr/bin/python3 tests/parity/gen_quantizer.py
Tensors over time are [B, T, D] (read back as [B*T, D]); F.interpolate takes [B, D, T]. The gradients are of
sum(z_q * dy) + commit_weight * commit_loss w.r.t. z_e, by torch's autograd through the straight-through
estimator and the stop-gradient commitment loss."""
import torch
import torch.nn.functional as F

from fixture_io import save_case

torch.set_default_dtype(torch.float64)


def nearest(x, codebook):
    """MoMask's squared distance ||x||^2 - 2 x C^T + ||c||^2 and its argmin; also the gap to the runner-up."""
    dist = (x ** 2).sum(-1, keepdim=True) - 2 * x @ codebook.t() + (codebook ** 2).sum(-1)[None]
    top2 = dist.topk(2, dim=-1, largest=False).values
    return dist.argmin(-1), (top2[:, 1] - top2[:, 0]).min().item() if x.shape[0] else float("inf")


def hr_quantize_full(x, codebook, scales):
    """MoMask++'s batched loop for an unpadded batch: x [B, T, D] -> (f, commit, codes, r_downs, gap)."""
    B, T, D = x.shape
    r = x.permute(0, 2, 1)  # [B, D, T]
    f = torch.zeros_like(r)
    commit, codes, downs, gap = 0.0, [], [], float("inf")
    for s in scales:
        r_down = r if s == 1 else F.interpolate(r, size=int(T // s), mode="area")
        flat = r_down.permute(0, 2, 1).reshape(-1, D)
        ids, g = nearest(flat, codebook)
        gap = min(gap, g)
        q = codebook[ids].reshape(B, -1, D).permute(0, 2, 1)
        up = F.interpolate(q, size=T, mode="linear")
        r = r - up
        f = f + up
        commit = commit + F.mse_loss(x, f.permute(0, 2, 1).detach())
        codes.append(ids.reshape(B, -1))
        downs.append(flat)
    return f.permute(0, 2, 1), commit / len(scales), codes, downs, gap


def hr_quantize_padded(x, lengths, codebook, scales):
    """The same loop run on each sample's valid prefix (n frames, max(1, n // s) codes at scale s); the
    commitment loss is the MSE over every valid element of the batch, averaged over scales."""
    B, T, D = x.shape
    f = torch.zeros_like(x)
    commit_sums = [0.0] * len(scales)
    codes = [torch.full((B, max(1, T // s)), -1, dtype=torch.long) for s in scales]
    downs = [[] for _ in scales]
    gap = float("inf")
    for b, n in enumerate(lengths):
        r = x[b : b + 1, :n].permute(0, 2, 1)
        fb = torch.zeros_like(r)
        for i, s in enumerate(scales):
            m = max(1, n // s)
            r_down = F.interpolate(r, size=m, mode="area")
            flat = r_down[0].t()
            ids, g = nearest(flat, codebook)
            gap = min(gap, g)
            up = F.interpolate(codebook[ids].t()[None], size=n, mode="linear")
            r = r - up
            fb = fb + up
            commit_sums[i] = commit_sums[i] + ((x[b, :n] - fb[0].t().detach()) ** 2).sum()
            codes[i][b, :m] = ids
            downs[i].append(flat)
        f = torch.cat([f[:b], torch.cat([fb[0].t(), torch.zeros(T - n, D)])[None], f[b + 1 :]])
    valid = sum(lengths) * D
    commit = sum(c / valid for c in commit_sums) / len(scales)
    return f, commit, codes, [torch.cat(d) for d in downs], gap


def make_case(name, seed, B, T, D, K, scales, lengths, weight):
    for attempt in range(100):
        g = torch.Generator().manual_seed(seed + attempt)
        codebook = torch.randn(K, D, generator=g)
        x = torch.randn(B, T, D, generator=g)
        if lengths is None:
            f, commit, codes, downs, gap = hr_quantize_full(x, codebook, scales)
        else:
            f, commit, codes, downs, gap = hr_quantize_padded(x, lengths, codebook, scales)
        if gap > 1e-2:  # argmin far from a tie, so float32 and float64 agree on every code
            break
    else:
        raise RuntimeError("no well-separated draw")
    x = x.clone().requires_grad_(True)
    if lengths is None:
        f, commit, codes, downs, _ = hr_quantize_full(x, codebook, scales)
        mask = torch.ones(B, T, 1)
    else:
        f, commit, codes, downs, _ = hr_quantize_padded(x, lengths, codebook, scales)
        mask = (torch.arange(T)[None, :, None] < torch.tensor(lengths)[:, None, None]).double()
    z_q = (x + (f - x).detach()) * mask  # straight-through; padded rows of the output are 0
    dy = torch.randn(B, T, D, generator=g)
    (z_q * dy).sum().add(weight * commit).backward()
    tensors = {"z_e": x, "codebook": codebook, "z_q": z_q, "commit": torch.tensor([float(commit)]), "dz_q": dy,
               "dz_e": x.grad, "lengths": torch.tensor(lengths if lengths else [T] * B)}
    for i, c in enumerate(codes):
        tensors[f"codes.{i}"] = c
    save_case(name, tensors, {"scales": scales, "commit_weight": weight, "codebook_size": K, "code_dim": D})
    return x.detach(), codebook, codes, downs


# --- A full batch: exactly MoMask++'s batched F.interpolate loop (T = 10: overlapping area windows).
make_case("quantizer_full", 10, B=2, T=10, D=3, K=7, scales=[8, 4, 2, 1], lengths=None, weight=0.02)
# --- A padded batch with lengths that do not divide, and a sample shorter than the coarsest scale.
make_case("quantizer_padded", 20, B=3, T=9, D=4, K=10, scales=[8, 4, 2, 1], lengths=[9, 6, 3], weight=0.7)


# --- One EMA step (MoMask QuantizeEMAReset, without the random dead-code reset: every EMA count stays >= 1).
g = torch.Generator().manual_seed(30)
K, D, mu = 6, 3, 0.9
codebook = torch.randn(K, D, generator=g)
code_sum = torch.randn(K, D, generator=g)
code_count = 2.0 + torch.rand(K, generator=g) * 3  # all codes alive before and after the step
x = torch.randn(2, 8, D, generator=g)
scales = [4, 2, 1]
_, _, codes, downs, _ = hr_quantize_full(x, codebook, scales)
vectors = torch.cat(downs)
ids = torch.cat([c.reshape(-1) for c in codes])
onehot = F.one_hot(ids, K).double()
new_sum = mu * code_sum + (1 - mu) * onehot.t() @ vectors
new_count = mu * code_count + (1 - mu) * onehot.sum(0)
usage = (new_count >= 1.0).double()[:, None]
assert bool((usage == 1).all())
new_codebook = usage * new_sum / new_count[:, None]
save_case("quantizer_ema", {"z_e": x, "codebook": codebook, "code_sum": code_sum, "code_count": code_count,
                            "new_codebook": new_codebook, "new_code_sum": new_sum, "new_code_count": new_count,
                            "ids": ids}, {"scales": scales, "ema_decay": mu})
