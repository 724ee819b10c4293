"""Parity fixtures for the losses and the optimisation tools: F.mse_loss, F.smooth_l1_loss, masked means,
the Gaussian KL, DINO's loss and centre update, torch.optim.AdamW on nn.Linear (constant lr, and driven by a
LambdaLR warmup-cosine schedule with a frozen bias), the schedule itself and clip_grad_norm_.
Regenerate: /usr/bin/python3 tests/parity/gen_loss_optim.py
Everything is float64. Scalar hyperparameters are stored as 0-d tensors so the C++ test reads them from the
fixture instead of repeating them."""
import math

import torch
import torch.nn.functional as F

from fixture_io import params_of, save_case

torch.manual_seed(0)
torch.set_default_dtype(torch.float64)


def scalar(v):
    return torch.tensor(float(v))


def value_and_grads(fn, *inputs):
    """fn(*inputs) -> scalar; returns the value and d value / d input for each input."""
    leaves = [x.clone().requires_grad_(True) for x in inputs]
    v = fn(*leaves)
    grads = torch.autograd.grad(v, leaves)
    return v.detach(), [g.detach() for g in grads]


# --- elementwise losses -------------------------------------------------------------------------------
pred, target = torch.randn(6, 5), torch.randn(6, 5)
v, (g,) = value_and_grads(lambda p: F.mse_loss(p, target), pred)
save_case("loss_mse", {"pred": pred, "target": target, "value": v, "grad": g})

pred, target = torch.randn(6, 5) * 1.5, torch.randn(6, 5) * 1.5  # residuals on both sides of beta
for name, beta in (("loss_smooth_l1_beta1", 1.0), ("loss_smooth_l1_beta05", 0.5)):
    v, (g,) = value_and_grads(lambda p: F.smooth_l1_loss(p, target, beta=beta), pred)
    save_case(name, {"pred": pred, "target": target, "beta": scalar(beta), "value": v, "grad": g}, {"beta": beta})

# --- masked means over a padded [B*T, D] batch ---------------------------------------------------------
B, T, D = 3, 4, 3
lengths = torch.tensor([4, 2, 3])
mask = (torch.arange(T)[None, :] < lengths[:, None]).to(torch.float64).reshape(B * T, 1)
pred, target = torch.randn(B * T, D) * 1.5, torch.randn(B * T, D) * 1.5
per_row = torch.randn(B * T, 1)


def masked_mean(x):  # mean over valid rows x columns
    return (x * mask).sum() / (mask.sum() * x.shape[1])


v_mse, (g_mse,) = value_and_grads(lambda p: masked_mean((p - target) ** 2), pred)
v_sl1, (g_sl1,) = value_and_grads(lambda p: masked_mean(F.smooth_l1_loss(p, target, reduction="none")), pred)
v_mean, (g_mean,) = value_and_grads(masked_mean, per_row)
save_case("loss_masked", {"pred": pred, "target": target, "lengths": lengths, "per_row": per_row,
                          "value_mse": v_mse, "grad_mse": g_mse, "value_smooth_l1": v_sl1, "grad_smooth_l1": g_sl1,
                          "value_mean": v_mean, "grad_mean": g_mean}, {"B": B, "T": T, "D": D})

# --- KL(N(mu, exp(logvar)) || N(0, I)) -----------------------------------------------------------------
mu, logvar = torch.randn(B * T, D), torch.randn(B * T, D)


def kl(m, lv):
    return -0.5 * (1 + lv - m.pow(2) - lv.exp())


v_kl_mean, g_kl_mean = value_and_grads(lambda m, lv: torch.mean(kl(m, lv)), mu, logvar)
v_kl_sum, g_kl_sum = value_and_grads(lambda m, lv: torch.mean(torch.sum(kl(m, lv), dim=1)), mu, logvar)
v_kl_mmean, g_kl_mmean = value_and_grads(lambda m, lv: masked_mean(kl(m, lv)), mu, logvar)
v_kl_msum, g_kl_msum = value_and_grads(lambda m, lv: (kl(m, lv).sum(1, keepdim=True) * mask).sum() / mask.sum(),
                                       mu, logvar)
save_case("loss_kl", {"mu": mu, "logvar": logvar, "lengths": lengths,
                      "value_mean": v_kl_mean, "grad_mu_mean": g_kl_mean[0], "grad_logvar_mean": g_kl_mean[1],
                      "value_sumdims": v_kl_sum, "grad_mu_sumdims": g_kl_sum[0], "grad_logvar_sumdims": g_kl_sum[1],
                      "value_masked_mean": v_kl_mmean, "grad_mu_masked_mean": g_kl_mmean[0],
                      "grad_logvar_masked_mean": g_kl_mmean[1],
                      "value_masked_sumdims": v_kl_msum, "grad_mu_masked_sumdims": g_kl_msum[0],
                      "grad_logvar_masked_sumdims": g_kl_msum[1]}, {"B": B, "T": T, "D": D})


# --- DINO ---------------------------------------------------------------------------------------------
class DINOLoss(torch.nn.Module):
    """DINO's loss for one process, written from the paper's definition: the teacher's two global views
    against every student view but the same one, averaged; then the EMA centre update."""

    def __init__(self, out_dim, ncrops, teacher_temp=0.04, student_temp=0.07, center_momentum=0.9):
        super().__init__()
        self.ncrops, self.teacher_temp, self.student_temp = ncrops, teacher_temp, student_temp
        self.center_momentum = center_momentum
        self.register_buffer("center", torch.zeros(1, out_dim))

    def forward(self, student_output, teacher_output):
        student_out = (student_output / self.student_temp).chunk(self.ncrops)
        teacher_out = F.softmax((teacher_output - self.center) / self.teacher_temp, dim=-1).detach().chunk(2)
        total, n_terms = 0, 0
        for iq, q in enumerate(teacher_out):
            for v in range(len(student_out)):
                if v == iq:
                    continue
                total = total + torch.sum(-q * F.log_softmax(student_out[v], dim=-1), dim=-1).mean()
                n_terms += 1
        self.update_center(teacher_output)
        return total / n_terms

    @torch.no_grad()
    def update_center(self, teacher_output):
        batch_center = torch.sum(teacher_output, dim=0, keepdim=True) / len(teacher_output)
        self.center = self.center * self.center_momentum + batch_center * (1 - self.center_momentum)


K, N, NCROPS = 7, 3, 4
dino = DINOLoss(K, NCROPS)
dino.center = torch.randn(1, K) * 0.1  # a centre after some updates, so its subtraction is exercised
center = dino.center.clone()
teacher = torch.randn(2 * N, K) * 0.2
student = (torch.randn(NCROPS * N, K) * 0.2).requires_grad_(True)
value = dino(student, teacher)
value.backward()
save_case("loss_dino", {"teacher": teacher, "student": student, "center": center, "value": value,
                        "grad_student": student.grad, "center_after": dino.center,
                        "teacher_temp": scalar(0.04), "student_temp": scalar(0.07), "center_momentum": scalar(0.9),
                        "ncrops": torch.tensor(NCROPS), "batch": torch.tensor(N)}, {"K": K, "N": N, "ncrops": NCROPS})


# --- the schedule -------------------------------------------------------------------------------------
def warmup_cosine(step, base, min_lr, warmup, total):
    if step < warmup:
        return base * step / warmup
    if step >= total:
        return min_lr
    progress = (step - warmup) / (total - warmup)
    return min_lr + (base - min_lr) * 0.5 * (1 + math.cos(math.pi * progress))


def lambda_lr_values(base, min_lr, warmup, total, n):
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=base)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: warmup_cosine(s, base, min_lr, warmup, total) / base)
    out = []
    for _ in range(n):
        out.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    return torch.tensor(out)


BASE, MIN, W, S = 1e-3, 1e-5, 5, 20
save_case("optim_schedule", {"lr": lambda_lr_values(BASE, MIN, W, S, S + 5), "base_lr": scalar(BASE),
                             "min_lr": scalar(MIN), "warmup_steps": torch.tensor(W), "total_steps": torch.tensor(S)},
          {"base_lr": BASE, "min_lr": MIN, "warmup_steps": W, "total_steps": S})


# --- AdamW on nn.Linear --------------------------------------------------------------------------------
def adamw_case(name, lr, weight_decay, schedule=None, freeze_bias=False, steps=10):
    lin = torch.nn.Linear(4, 3)
    with torch.no_grad():
        lin.bias.copy_(torch.randn(3) * 0.5)
    x, y = torch.randn(8, 4), torch.randn(8, 3)
    tensors = {"x": x, "y": y, **{k: v.clone() for k, v in params_of(lin).items()}, "lr": scalar(lr),
               "beta1": scalar(0.9), "beta2": scalar(0.999), "eps": scalar(1e-8), "weight_decay": scalar(weight_decay)}
    if freeze_bias:
        lin.bias.requires_grad_(False)
    opt = torch.optim.AdamW(lin.parameters(), lr=lr, betas=(0.9, 0.999), eps=1e-8, weight_decay=weight_decay)
    sched = None
    if schedule is not None:
        base, min_lr, warmup, total = schedule
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: warmup_cosine(s, base, min_lr, warmup, total) / base)
        tensors.update({"base_lr": scalar(base), "min_lr": scalar(min_lr), "warmup_steps": torch.tensor(warmup),
                        "total_steps": torch.tensor(total)})
    losses, lrs = [], []
    for k in range(1, steps + 1):
        opt.zero_grad()
        loss = F.mse_loss(lin(x), y)
        loss.backward()
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        if sched is not None:
            sched.step()
        losses.append(loss.item())
        for n, p in lin.named_parameters():
            tensors[f"step{k}.{n}"] = p.detach().clone()
    for n, p in lin.named_parameters():
        if p in opt.state:
            tensors["exp_avg." + n] = opt.state[p]["exp_avg"]
            tensors["exp_avg_sq." + n] = opt.state[p]["exp_avg_sq"]
    tensors.update({"loss": torch.tensor(losses), "lrs": torch.tensor(lrs), "steps": torch.tensor(steps)})
    save_case(name, tensors, {"in": 4, "out": 3, "freeze_bias": freeze_bias, "schedule": schedule})


adamw_case("optim_adamw", lr=1e-2, weight_decay=0.01)
adamw_case("optim_adamw_sched", lr=2e-2, weight_decay=0.05, schedule=(2e-2, 2e-3, 3, 10), freeze_bias=True)

# --- clip_grad_norm_ ------------------------------------------------------------------------------------
lin = torch.nn.Linear(4, 5)
grads = {"weight": torch.randn(5, 4) * 0.5, "bias": torch.randn(5) * 0.5}
tensors = {"grad." + n: g for n, g in grads.items()}
for tag, max_norm in (("small", 1.0), ("large", 100.0)):
    for n, p in lin.named_parameters():
        p.grad = grads[n].clone()
    total = torch.nn.utils.clip_grad_norm_(lin.parameters(), max_norm)
    tensors.update({f"max_norm_{tag}": scalar(max_norm), f"total_norm_{tag}": total,
                    **{f"clipped_{tag}.{n}": p.grad.clone() for n, p in lin.named_parameters()}})
save_case("optim_clip", tensors)
