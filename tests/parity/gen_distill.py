"""Parity fixtures for multi-view distillation (include/fcm/repr/distill.hpp).
Regenerate: /usr/bin/python3 tests/parity/gen_distill.py

A torch port of DINO's projection head (vision_transformer.DINOHead: MLP with GELU, L2-normalised bottleneck,
weight_norm'd last Linear without bias, weight_g fixed at 1) behind the paper's masked mean pooling (eq. 27),
and of DINO's multi-crop loss (main_dino.DINOLoss: teacher global views against every other student view,
averaged; EMA centre), all in float64. Parameter names are DINOHead's state-dict names, which the C++ head keeps."""
import torch
import torch.nn.functional as F

from fixture_io import grads_of, params_of, save_case

torch.manual_seed(0)
torch.set_default_dtype(torch.float64)

POOL_EPS = 1e-6


def masked_mean_pool(x, lengths):
    """x [B, T, d], lengths [B] -> [B, d]: eq. (27) with M the validity mask."""
    B, T, _ = x.shape
    m = (torch.arange(T)[None, :] < torch.tensor(lengths)[:, None]).to(x.dtype)
    return (x * m[..., None]).sum(1) / (m.sum(1, keepdim=True) + POOL_EPS)


class Head(torch.nn.Module):
    def __init__(self, in_dim, hidden, bottleneck, out_dim, nlayers=3, norm_last_layer=True):
        super().__init__()
        if nlayers == 1:
            self.mlp = torch.nn.Sequential(torch.nn.Linear(in_dim, bottleneck))
        else:
            layers = [torch.nn.Linear(in_dim, hidden), torch.nn.GELU()]
            for _ in range(nlayers - 2):
                layers += [torch.nn.Linear(hidden, hidden), torch.nn.GELU()]
            layers.append(torch.nn.Linear(hidden, bottleneck))
            self.mlp = torch.nn.Sequential(*layers)
        self.norm_last_layer = norm_last_layer
        if norm_last_layer:
            self.last_layer = torch.nn.utils.weight_norm(torch.nn.Linear(bottleneck, out_dim, bias=False))
            self.last_layer.weight_g.data.fill_(1)
            self.last_layer.weight_g.requires_grad = False
        else:
            self.last_layer = torch.nn.Linear(bottleneck, out_dim, bias=False)
        for n, p in self.named_parameters():  # non-trivial values so every nonlinearity is exercised
            if p.requires_grad:
                with torch.no_grad():
                    p.copy_(torch.randn_like(p) * 0.6)

    def forward(self, x, lengths):
        h = self.mlp(masked_mean_pool(x, lengths))
        return self.last_layer(F.normalize(h, dim=-1, p=2))


def head_params(module, prefix=""):
    return {k: v for k, v in params_of(module, prefix).items() if not k.endswith("weight_g")}


def padded(lengths, T, d):
    """[B, T, d] with junk (not zeros) in the padded rows: the pooling must ignore them."""
    return torch.randn(len(lengths), T, d)


def head_case(name, nlayers, norm_last_layer):
    d, hidden, bottleneck, K = 6, 8, 5, 9
    head = Head(d, hidden, bottleneck, K, nlayers, norm_last_layer)
    lengths, T = [5, 3, 1], 5
    x = padded(lengths, T, d).requires_grad_(True)
    y = head(x, lengths)
    dy = torch.randn_like(y)
    (y * dy).sum().backward()
    save_case(name, {"x": x.reshape(-1, d), "lengths": torch.tensor(lengths), "y": y, "dy": dy,
                     "dx": x.grad.reshape(-1, d), **head_params(head), **grads_of(head)},
              {"in": d, "hidden": hidden, "bottleneck": bottleneck, "out": K, "layers": nlayers,
               "norm_last_layer": norm_last_layer, "T": T})


head_case("distill_head", 3, True)
head_case("distill_head_plain_2layers", 2, False)


class DINOLoss(torch.nn.Module):
    """main_dino.DINOLoss for one process (no all_reduce), with the paper's temperatures and no teacher
    temperature warm-up (the paper fixes 0.04)."""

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


# --- 2 global + 4 local views through student and teacher heads, the loss and its gradients ------------------
d, hidden, bottleneck, K, B = 5, 8, 4, 11, 3
student = Head(d, hidden, bottleneck, K)
teacher = Head(d, hidden, bottleneck, K)
WEIGHT = 0.02  # the backward runs on WEIGHT * loss, as a training step at the schedule's peak does
global_lengths, global_T = [6, 4, 5], 6
local = [([3, 2, 2], 3), ([2, 1, 3], 3), ([4, 2, 1], 4), ([1, 1, 2], 2)]
views = [(global_lengths, global_T)] * 2 + local
teacher_feats = [padded(global_lengths, global_T, d) for _ in range(2)]
# the student's global views are the same inputs seen by a different encoder: other features
student_feats = [padded(l, T, d).requires_grad_(True) for (l, T) in views]
dino = DINOLoss(K, len(views))
with torch.no_grad():
    dino.center = torch.randn(1, K) * 0.1
center = dino.center.clone()
with torch.no_grad():
    t_out = torch.cat([teacher(f, global_lengths) for f in teacher_feats])
s_out = torch.cat([student(f, l) for f, (l, _) in zip(student_feats, views)])
value = dino(s_out, t_out)
(WEIGHT * value).backward()
tensors = {"center": center, "center_after": dino.center, "value": value, "weight": torch.tensor(WEIGHT),
           "teacher_out": t_out, "student_out": s_out,
           **head_params(student), **grads_of(student), **head_params(teacher, "teacher.")}
for i, f in enumerate(teacher_feats):
    tensors[f"tf{i}"] = f.reshape(-1, d)
    tensors[f"tl{i}"] = torch.tensor(global_lengths)
for v, (f, (l, _)) in enumerate(zip(student_feats, views)):
    tensors[f"sf{v}"] = f.detach().reshape(-1, d)
    tensors[f"sl{v}"] = torch.tensor(l)
    tensors[f"dsf{v}"] = f.grad.reshape(-1, d)
save_case("distill_multiview", tensors, {"in": d, "hidden": hidden, "bottleneck": bottleneck, "out": K, "batch": B,
                                         "views": len(views), "global_views": 2})
