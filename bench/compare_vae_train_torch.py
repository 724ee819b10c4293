"""One paper-size VAE stage-1 training step against PyTorch, in one invocation (issue 16, target 3(b)): fcm's
BM_VaeStage1Step (bench/bench_repr.cpp) and the same step in torch, at 1 and 2 threads, with and without
multi-view distillation.

    /usr/bin/python3 bench/compare_vae_train_torch.py build-native/bench/fcm_bench_repr \\
        [--rounds 3] [--repetitions 3] [--variants plain,distill] [--json out.json]

The step (both sides): the Hybrid representation at run::TrainConfig's defaults (the paper's where it gives
them): MotionEncoder / MotionDecoder d 256, 6 layers (3 in + 3 out skip blocks), 4 heads, MLP 1024, dropout
0.1; token head 256 -> 64, MultiScaleRvq 1024 codes x 64, scales {8, 4, 2, 1}, straight-through, commitment
0.01; GaussianBranch 256 -> 192 (mu, logvar), KL 1e-4; ResidualMlpCoupling 256, hidden 512, 2 blocks. Batch
64 full 196-frame samples (263 features), the paper gives no VAE batch size; 64 is data.batch_size's default.
Loss: rec (MSE) + 0.5 FK (recover_from_ric joints) + 0.01 commit + 1e-4 KL [+ 0.02 DINO distillation].
Then: gradient-norm check and clip at 1, AdamW (lr 2e-4, betas 0.9 / 0.99, eps 1e-8, weight decay 0), the
EMA codebook step (MoMask's QuantizeEMAReset with dead-code reset), and with distillation the teacher's EMA.

Distillation (train/distiller.hpp, repr/distill.hpp): 2 global views (the clean batch; the student's are the
main forward's mu, the teacher runs once on x in evaluation mode) and 4 local views (crop 30-70%, log-uniform
time warp 0.8-1.25, noise 0.05, a 20% masked span; padded batches) through the student encoder + mu head;
DINO heads 192 -> 256 -> 256 -> 64 -> L2 norm -> weight-normed 1024 prototypes on the masked mean pool;
teacher temp 0.04, student 0.07, EMA centre; DINO's cosine teacher momentum from 0.996.

Each round times fcm (1 and 2 threads) and then torch (1 and 2 threads); the rounds alternate the two so
that a change of the machine's load hits both. The table gives medians over rounds, and the ratio column is
the median of the per-round ratios best torch / best fcm (> 1: fcm faster). Torch runs in a child process
with OMP_NUM_THREADS / OPENBLAS_NUM_THREADS set (torch.set_num_threads alone leaves Debian's pthreads
OpenBLAS at one thread per core). The torch modules are ports of tests/parity/gen_vae.py, gen_repr.py,
gen_quantizer.py, gen_kinematic.py and gen_distill.py (which write fixtures when imported, so the pieces are
repeated here), in float32, training mode."""
import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time

import torch
import torch.nn.functional as F

FEATS, FRAMES, BATCH = 263, 196, 64
D, LAYERS, HEADS, HIDDEN, DROPOUT, MAX_LATENT = 256, 6, 4, 1024, 0.1, 256
TOKEN, LATENT, CODES, SCALES = 64, 192, 1024, (8, 4, 2, 1)
COUPLING_HIDDEN, COUPLING_BLOCKS = 512, 2
W_FK, W_COMMIT, W_KL, W_DIS = 0.5, 0.01, 1e-4, 0.02
LR, BETAS, EPS, WD, CLIP = 2e-4, (0.9, 0.99), 1e-8, 0.0, 1.0
EMA, DEAD, RESET_MIN = 0.99, 1.0, 5.0
LOCAL_VIEWS, CROP, WARP, NOISE, MASK = 4, (0.3, 0.7), (0.8, 1.25), 0.05, 0.2
PROTOS, HEAD_HIDDEN, BOTTLENECK, T_TEMP, S_TEMP, CENTER_M, TEACHER_M = 1024, 256, 64, 0.04, 0.07, 0.9, 0.996
TOTAL_STEPS, DIS_WARMUP = 100000, 2000
STD = 0.1  # the synthetic normaliser of bench_repr.cpp: mean 0, std 0.1


def valid_mask(time_, lengths):  # [B, T] bool, or None for a full batch
    if all(l == time_ for l in lengths):
        return None
    return torch.arange(time_)[None, :] < torch.tensor(lengths)[:, None]


def apply_mask(x, mask):
    return x if mask is None else x * mask[..., None].to(x.dtype)


class Attention(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.hd = D // HEADS
        self.q_proj, self.k_proj, self.v_proj, self.out_proj = (torch.nn.Linear(D, D) for _ in range(4))

    def forward(self, x, mask):
        b, t, d = x.shape
        split = lambda m: m.view(b, t, HEADS, self.hd).transpose(1, 2)
        q, k, v = split(self.q_proj(x)), split(self.k_proj(x)), split(self.v_proj(x))
        s = q @ k.transpose(-1, -2) / math.sqrt(self.hd)
        if mask is not None:
            s = s.masked_fill(~mask[:, None, None, :], float("-inf"))
        o = (torch.softmax(s, dim=-1) @ v).transpose(1, 2).reshape(b, t, d)
        return apply_mask(self.out_proj(o), mask)


class TransformerLayer(torch.nn.Module):  # pre-LN, dropout on both residual branches (nn/transformer.hpp)
    def __init__(self):
        super().__init__()
        self.norm1, self.norm2 = torch.nn.LayerNorm(D), torch.nn.LayerNorm(D)
        self.attn = Attention()
        self.fc1, self.fc2 = torch.nn.Linear(D, HIDDEN), torch.nn.Linear(HIDDEN, D)

    def forward(self, x, mask):
        x = x + F.dropout(self.attn(self.norm1(x), mask), DROPOUT, self.training)
        x = x + F.dropout(self.fc2(F.gelu(self.fc1(self.norm2(x)), approximate="tanh")), DROPOUT, self.training)
        return apply_mask(x, mask)


class SkipTransformer(torch.nn.Module):
    def __init__(self):
        super().__init__()
        k = LAYERS // 2
        self.input_blocks = torch.nn.ModuleList([TransformerLayer() for _ in range(k)])
        self.output_blocks = torch.nn.ModuleList([TransformerLayer() for _ in range(k)])
        self.linear_blocks = torch.nn.ModuleList([torch.nn.Linear(2 * D, D) for _ in range(k)])
        self.norm = torch.nn.LayerNorm(D)

    def forward(self, x, mask):
        skips = []
        for blk in self.input_blocks:
            x = blk(x, mask)
            skips.append(x)
        for blk, lin in zip(self.output_blocks, self.linear_blocks):
            x = blk(lin(torch.cat([x, skips.pop()], dim=-1)), mask)
        return apply_mask(self.norm(x), mask)


def masked_conv(conv, x, mask_in, mask_out):  # x [B, T, C]
    y = conv(apply_mask(x, mask_in).transpose(1, 2)).transpose(1, 2)
    return apply_mask(y, mask_out)


class Encoder(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.input_proj = torch.nn.Linear(FEATS, D)
        self.down = torch.nn.ModuleList([torch.nn.Conv1d(D, D, 4, stride=2, padding=1) for _ in range(2)])
        self.pos = torch.nn.Parameter(torch.zeros(MAX_LATENT, D))
        self.transformer = SkipTransformer()

    def forward(self, x, time_, lengths):  # x [B, T, 263] -> [B, T/4, D], latent lengths
        h = self.input_proj(x)
        for conv in self.down:
            t2, l2 = time_ // 2, [l // 2 for l in lengths]
            h = F.gelu(masked_conv(conv, h, valid_mask(time_, lengths), valid_mask(t2, l2)), approximate="tanh")
            time_, lengths = t2, l2
        return self.transformer(h + self.pos[:time_], valid_mask(time_, lengths)), time_, lengths


class Decoder(torch.nn.Module):  # full-length batches only (the main batch): batched resampling
    def __init__(self):
        super().__init__()
        self.input_proj = torch.nn.Linear(TOKEN + LATENT, D)
        self.pos = torch.nn.Parameter(torch.zeros(MAX_LATENT, D))
        self.transformer = SkipTransformer()
        self.up = torch.nn.ModuleList([torch.nn.Conv1d(D, D, 3, padding=1) for _ in range(2)])
        self.output_proj = torch.nn.Linear(D, FEATS)

    def forward(self, z, time_):
        h = self.transformer(self.input_proj(z) + self.pos[: z.shape[1]], None)
        for conv, t in zip(self.up, (time_ // 2, time_)):
            h = F.interpolate(h.transpose(1, 2), size=t, mode="linear", align_corners=False)
            h = F.gelu(conv(h), approximate="tanh").transpose(1, 2)
        return self.output_proj(h)


class Quantizer(torch.nn.Module):
    """MoMask++'s multi-scale residual quantiser with one shared EMA codebook (gen_quantizer.py's batched loop)."""

    def __init__(self):
        super().__init__()
        self.register_buffer("codebook", torch.zeros(CODES, TOKEN))
        self.register_buffer("code_sum", torch.zeros(CODES, TOKEN))
        self.register_buffer("code_count", torch.zeros(CODES))
        self.initialised = False

    def forward(self, x):  # x [B, n, 64] -> z_q, commit, (vectors, ids) for the EMA step
        B, T, Dq = x.shape
        if not self.initialised:  # MoMask's init: the codebook from the first batch
            with torch.no_grad():
                flat = x.detach().reshape(-1, Dq)
                self.codebook.copy_(flat[:CODES])
                self.code_sum.copy_(self.codebook)
                self.code_count.fill_(1.0)
            self.initialised = True
        r = x.detach().permute(0, 2, 1)
        f = torch.zeros_like(r)
        commit, vectors, ids = 0.0, [], []
        cb = self.codebook
        cb2 = (cb ** 2).sum(-1)[None]
        for s in SCALES:
            r_down = r if s == 1 else F.interpolate(r, size=max(1, T // s), mode="area")
            flat = r_down.permute(0, 2, 1).reshape(-1, Dq)
            dist = (flat ** 2).sum(-1, keepdim=True) - 2 * flat @ cb.t() + cb2
            k = dist.argmin(-1)
            q = cb[k].reshape(B, -1, Dq).permute(0, 2, 1)
            up = q if s == 1 else F.interpolate(q, size=T, mode="linear", align_corners=False)
            r = r - up
            f = f + up
            commit = commit + F.mse_loss(x, f.permute(0, 2, 1))
            vectors.append(flat)
            ids.append(k)
        z_q = x + (f.permute(0, 2, 1) - x).detach()  # straight-through
        return z_q, commit / len(SCALES), (torch.cat(vectors), torch.cat(ids))

    @torch.no_grad()
    def update(self, vectors, ids):  # MoMask QuantizeEMAReset, reset only with > 5 K vectors (MoMask++)
        count = torch.bincount(ids, minlength=CODES).to(vectors.dtype)
        batch_sum = torch.zeros_like(self.code_sum).index_add_(0, ids, vectors)
        self.code_sum.mul_(EMA).add_(batch_sum, alpha=1 - EMA)
        self.code_count.mul_(EMA).add_(count, alpha=1 - EMA)
        alive = (self.code_count >= DEAD)[:, None]
        new = self.code_sum / self.code_count.clamp_min(1e-12)[:, None]
        if vectors.shape[0] > RESET_MIN * CODES:
            rand = vectors[torch.randperm(vectors.shape[0])[:CODES]]
            self.codebook.copy_(torch.where(alive, new, rand))
            self.code_sum.copy_(torch.where(alive, self.code_sum, rand))
            self.code_count.copy_(torch.where(alive[:, 0], self.code_count, torch.ones_like(self.code_count)))
        else:
            self.codebook.copy_(torch.where(alive, new, self.codebook))


class Coupling(torch.nn.Module):
    def __init__(self):
        super().__init__()
        c = TOKEN + LATENT
        self.norms = torch.nn.ModuleList([torch.nn.LayerNorm(c) for _ in range(COUPLING_BLOCKS)])
        self.fc1 = torch.nn.ModuleList([torch.nn.Linear(c, COUPLING_HIDDEN) for _ in range(COUPLING_BLOCKS)])
        self.fc2 = torch.nn.ModuleList([torch.nn.Linear(COUPLING_HIDDEN, c) for _ in range(COUPLING_BLOCKS)])

    def forward(self, z_q, z_c):
        x = torch.cat([z_q, z_c], dim=-1)
        for n, a, b in zip(self.norms, self.fc1, self.fc2):
            x = x + b(F.gelu(a(n(x)), approximate="tanh"))
        return x


class Autoencoder(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.encoder, self.decoder = Encoder(), Decoder()
        self.token_head = torch.nn.Linear(D, TOKEN)
        self.quantizer = Quantizer()
        self.mu, self.logvar = torch.nn.Linear(D, LATENT), torch.nn.Linear(D, LATENT)
        self.coupling = Coupling()

    def forward(self, x):  # x [B, T, 263] (full length)
        h, n, _ = self.encoder(x, x.shape[1], [x.shape[1]] * x.shape[0])
        z_q, commit, ema = self.quantizer(self.token_head(h))
        mu = self.mu(h)
        logvar = torch.clamp(self.logvar(h), -30.0, 20.0)
        z_c = mu + torch.exp(0.5 * logvar) * torch.randn_like(mu)
        kl = (0.5 * (mu ** 2 + torch.exp(logvar) - 1 - logvar)).mean()
        y = self.decoder(self.coupling(z_q, z_c), x.shape[1])
        return y, mu, commit, kl, ema


def qrot(q, v):
    u = q[..., 1:]
    uv = torch.cross(u, v, dim=-1)
    return v + 2 * (q[..., :1] * uv + torch.cross(u, uv, dim=-1))


def recover_from_ric(x):  # x [B, T, 263] denormalised -> joints [B, T, 22, 3] (gen_kinematic.py, batched)
    B, n = x.shape[:2]
    theta = torch.cat([x.new_zeros(B, 1), torch.cumsum(x[:, :-1, 0], dim=1)], dim=1)
    zero = torch.zeros_like(theta)
    qinv = torch.stack([torch.cos(theta), zero, -torch.sin(theta), zero], dim=-1)
    step = torch.stack([x[:, :-1, 1], x.new_zeros(B, n - 1), x[:, :-1, 2]], dim=-1)
    r = torch.cumsum(qrot(qinv, torch.cat([x.new_zeros(B, 1, 3), step], dim=1)), dim=1)
    root = torch.stack([r[..., 0], x[..., 3], r[..., 2]], dim=-1)
    joints = qrot(qinv[:, :, None, :].expand(B, n, 21, 4), x[..., 4:67].reshape(B, n, 21, 3))
    joints = joints + torch.stack([r[..., 0], zero, r[..., 2]], dim=-1)[:, :, None, :]
    return torch.cat([root[:, :, None, :], joints], dim=2)


def kinematic_stage1(pred, target):  # rec + 0.5 FK over a full batch
    rec = ((pred - target) ** 2).mean()
    with torch.no_grad():
        jt = recover_from_ric(target * STD)
    fk = ((recover_from_ric(pred * STD) - jt) ** 2).mean()
    return rec + W_FK * fk


class Head(torch.nn.Module):  # DINOHead behind masked mean pooling (gen_distill.py)
    def __init__(self):
        super().__init__()
        self.mlp = torch.nn.Sequential(torch.nn.Linear(LATENT, HEAD_HIDDEN), torch.nn.GELU(),
                                       torch.nn.Linear(HEAD_HIDDEN, HEAD_HIDDEN), torch.nn.GELU(),
                                       torch.nn.Linear(HEAD_HIDDEN, BOTTLENECK))
        self.last_layer = torch.nn.utils.weight_norm(torch.nn.Linear(BOTTLENECK, PROTOS, bias=False))
        self.last_layer.weight_g.data.fill_(1)
        self.last_layer.weight_g.requires_grad = False

    def forward(self, x, lengths):  # x [B, T, d]
        m = valid_mask(x.shape[1], lengths)
        if m is None:
            pooled = x.mean(1)
        else:
            m = m.to(x.dtype)
            pooled = (x * m[..., None]).sum(1) / (m.sum(1, keepdim=True) + 1e-6)
        return self.last_layer(F.normalize(self.mlp(pooled), dim=-1, p=2))


def make_local_views(x, gen):
    """x [B, T, 263] -> LOCAL_VIEWS padded batches (view [B, T_v, 263], lengths), repr/distill.hpp's make_views."""
    B, T, _ = x.shape
    views = []
    for _ in range(LOCAL_VIEWS):
        samples, lengths = [], []
        for b in range(B):
            frac = CROP[0] + (CROP[1] - CROP[0]) * torch.rand((), generator=gen).item()
            crop = min(max(round(frac * T), min(4, T)), T)
            start = int(torch.randint(0, T - crop + 1, (), generator=gen))
            warp = math.exp(math.log(WARP[0]) + (math.log(WARP[1]) - math.log(WARP[0])) * torch.rand((), generator=gen).item())
            out = max(min(4, crop), round(warp * crop))
            s = F.interpolate(x[b : b + 1, start : start + crop].transpose(1, 2), size=out, mode="linear",
                              align_corners=False).transpose(1, 2)[0]
            s = s + NOISE * torch.randn(s.shape, generator=gen)
            mlen = round(MASK * out)
            if mlen > 0:
                ms = int(torch.randint(0, out - mlen + 1, (), generator=gen))
                s[ms : ms + mlen] = 0
            samples.append(s)
            lengths.append(out)
        tv = max(lengths)
        v = x.new_zeros(B, tv, FEATS)
        for b, s in enumerate(samples):
            v[b, : s.shape[0]] = s
        views.append((v, lengths))
    return views


class Distiller:
    def __init__(self, model):
        import copy
        self.student_head = Head()
        self.teacher_encoder = copy.deepcopy(model.encoder)
        self.teacher_mu = copy.deepcopy(model.mu)
        self.teacher_head = Head()  # weight_norm's hook tensor cannot be deep-copied: load the state instead
        self.teacher_head.load_state_dict(self.student_head.state_dict())
        for m in (self.teacher_encoder, self.teacher_mu, self.teacher_head):
            m.eval()
            for p in m.parameters():
                p.requires_grad_(False)
        self.center = torch.zeros(1, PROTOS)
        self.gen = torch.Generator().manual_seed(5)

    def loss(self, model, x, main_mu):
        B, T, _ = x.shape
        views = make_local_views(x, self.gen)
        with torch.no_grad():
            th, _, tl = self.teacher_encoder(x, T, [T] * B)
            t_out = self.teacher_head(self.teacher_mu(th), tl)
            teacher = F.softmax((t_out - self.center) / T_TEMP, dim=-1)
        n = main_mu.shape[1]
        student = [self.student_head(main_mu, [n] * B)] * 2  # both global views: the main forward's mu
        for v, lengths in views:
            h, _, ll = model.encoder(v, v.shape[1], lengths)
            mu = apply_mask(model.mu(h), valid_mask(h.shape[1], ll))
            student.append(self.student_head(mu, ll))
        total, terms = 0.0, 0
        for iq in range(2):
            for vi, s in enumerate(student):
                if vi == iq:
                    continue
                total = total + torch.sum(-teacher * F.log_softmax(s / S_TEMP, dim=-1), dim=-1).mean()
                terms += 1
        with torch.no_grad():  # teacher output twice (both globals), so its mean is t_out's
            self.center = self.center * CENTER_M + t_out.mean(0, keepdim=True) * (1 - CENTER_M)
        return total / terms

    @torch.no_grad()
    def update_teacher(self, model, step):
        m = 1 - (1 - TEACHER_M) * (math.cos(math.pi * step / TOTAL_STEPS) + 1) / 2
        for t_mod, s_mod in ((self.teacher_encoder, model.encoder), (self.teacher_mu, model.mu),
                             (self.teacher_head, self.student_head)):
            for pt, ps in zip(t_mod.state_dict().values(), s_mod.state_dict().values()):
                if pt.dtype.is_floating_point:
                    pt.mul_(m).add_(ps, alpha=1 - m)


def warmup_cosine(step, warmup=2000):
    if step < warmup:
        return LR * (step + 1) / warmup
    return 0.5 * LR * (1 + math.cos(math.pi * (step - warmup) / (TOTAL_STEPS - warmup)))


def torch_worker(variant, threads, reps):
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = Autoencoder()
    model.train()
    distill = Distiller(model) if variant == "distill" else None
    params = [p for p in model.parameters() if p.requires_grad]
    if distill:
        params += [p for p in distill.student_head.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=LR, betas=BETAS, eps=EPS, weight_decay=WD)
    g = torch.Generator().manual_seed(11)
    x = torch.randn(BATCH, FRAMES, FEATS, generator=g)
    state = {"s": DIS_WARMUP}

    def step():
        s = state["s"]
        opt.zero_grad(set_to_none=True)
        y, mu, commit, kl, (vectors, ids) = model(x)
        loss = kinematic_stage1(y, x) + W_COMMIT * commit + W_KL * kl
        if distill:
            loss = loss + W_DIS * distill.loss(model, x, mu)
        loss.backward()
        norm = torch.nn.utils.clip_grad_norm_(params, CLIP)
        if not (math.isfinite(loss.item()) and math.isfinite(norm.item())):
            raise RuntimeError("non-finite loss or gradient")
        for group in opt.param_groups:
            group["lr"] = warmup_cosine(s)
        opt.step()
        model.quantizer.update(vectors, ids)
        if distill:
            distill.update_teacher(model, s)
        state["s"] = s + 1

    step()  # warm-up, as BM_VaeStage1Step: the codebook from the first batch, AdamW's moments allocated
    runs = []
    for _ in range(reps):
        t0 = time.perf_counter()
        step()
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs)


def torch_time(variant, threads, reps):
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), OPENBLAS_NUM_THREADS=str(threads))
    res = subprocess.run([sys.executable, __file__, "--torch-worker", variant, str(threads), str(reps)],
                         env=env, check=True, capture_output=True, text=True)
    return json.loads(res.stdout)


def fcm_times(binary, threads, reps, variants):
    """{'plain'|'distill': median seconds} from BM_VaeStage1Step at `threads` compute threads (its second
    argument; OMP_NUM_THREADS matches it for the native build's OpenMP team)."""
    args = "|".join("1" if v == "distill" else "0" for v in variants)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    # --benchmark_min_time=0.01: one step per repetition (a step takes seconds), as the torch side.
    res = subprocess.run([binary, f"--benchmark_filter=BM_VaeStage1Step/({args})/{threads}/", "--benchmark_format=json",
                          f"--benchmark_repetitions={reps}", "--benchmark_min_time=0.01",
                          f"--benchmark_report_aggregates_only={'true' if reps > 1 else 'false'}"],
                         env=env, check=True, capture_output=True, text=True)
    wanted = "median" if reps > 1 else None
    out = {}
    for b in json.loads(res.stdout)["benchmarks"]:
        if b.get("aggregate_name") != wanted:
            continue
        scale = {"ms": 1e-3, "us": 1e-6, "ns": 1e-9, "s": 1.0}[b["time_unit"]]
        out["distill" if "BM_VaeStage1Step/1/" in b["run_name"] else "plain"] = b["real_time"] * scale
    return out


def main():
    if len(sys.argv) == 5 and sys.argv[1] == "--torch-worker":
        print(json.dumps(torch_worker(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("binary")
    ap.add_argument("--rounds", type=int, default=3, help="fcm-then-torch rounds; medians over them")
    ap.add_argument("--repetitions", type=int, default=3, help="timed steps per side, thread count and round")
    ap.add_argument("--variants", default="plain,distill", help="plain (no distillation), distill, or both")
    ap.add_argument("--json", help="also write every round's raw times (seconds) to this file")
    args = ap.parse_args()
    variants = args.variants.split(",")
    print(f"torch {torch.__version__}, load {os.getloadavg()[0]:.2f}", flush=True)
    rounds, loads = [], [os.getloadavg()[0]]
    started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    for r in range(args.rounds):
        fcm = {th: fcm_times(args.binary, th, args.repetitions, variants) for th in (1, 2)}
        tor = {(v, th): torch_time(v, th, args.repetitions) for v in variants for th in (1, 2)}
        rounds.append((fcm, tor))
        loads.append(os.getloadavg()[0])
        print(f"round {r + 1}/{args.rounds} done, load {os.getloadavg()[0]:.2f}", flush=True)
    print(f"load after {os.getloadavg()[0]:.2f}")
    med = statistics.median
    frames = BATCH * FRAMES
    print("\n| stage-1 step (batch 64 x 196 frames) | fcm 1T | fcm 2T | torch 1T | torch 2T | best torch / best fcm |")
    print("|---|---:|---:|---:|---:|---:|")
    for v in variants:
        f1, f2 = med([f[1][v] for f, _ in rounds]), med([f[2][v] for f, _ in rounds])
        t1, t2 = med([t[(v, 1)] for _, t in rounds]), med([t[(v, 2)] for _, t in rounds])
        ratio = med([min(t[(v, 1)], t[(v, 2)]) / min(f[1][v], f[2][v]) for f, t in rounds])
        label = "with distillation" if v == "distill" else "without distillation"
        print(f"| {label} | {f1:.2f} s | {f2:.2f} s | {t1:.2f} s | {t2:.2f} s | {ratio:.2f} |")
        print(f"|   frames/s | {frames / f1:.0f} | {frames / f2:.0f} | {frames / t1:.0f} | {frames / t2:.0f} | |")
    print("\nper round, best fcm / best torch (s):")
    for n, (f, t) in enumerate(rounds):
        cells = [f"{v} {min(f[1][v], f[2][v]):.2f} / {min(t[(v, 1)], t[(v, 2)]):.2f}" for v in variants]
        print(f"  round {n + 1}: " + ", ".join(cells))
    if args.json:
        raw = [{"fcm": {f"{th}T {v}": s for th, d in f.items() for v, s in d.items()},
                "torch": {f"{th}T {v}": s for (v, th), s in t.items()}} for f, t in rounds]
        with open(args.json, "w") as fh:
            json.dump({"command": " ".join([sys.executable] + sys.argv), "torch": torch.__version__, "frames_per_step": frames,
                       "started_utc": started, "load_before_and_after_each_round": loads,
                       "seconds": raw}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
