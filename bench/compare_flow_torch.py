"""The flow head against PyTorch, in one invocation: one velocity evaluation of the CFG batch (2 samples) and a
full 40-step classifier-free-guided Euler sample, at 1 and 2 threads, for the Orbit and the Nova network at
the paper's size (15 blocks, d 512, 8 heads, MLP 2048, 49 latent frames, 32 text tokens, latent 256).

    /usr/bin/python3 bench/compare_flow_torch.py /tmp/fcm-bench-build/bench/fcm_bench_flow \\
        [--rounds 3] [--repetitions 3] [--sample-repetitions 1] [--blocks orbit,nova] [--precision fp32,bf16]

Each round times fcm (1 and 2 threads) and then torch (1 and 2 threads); the rounds alternate the two so
that a change of the machine's load hits both. The table gives medians over rounds, and the ratio column is
the median of the per-round ratios.

The torch network is written here from docs/flow.md's equations (tests/parity/gen_flow.py holds the parity
port, but it writes fixtures when imported). It runs the way a torch sampler would: float32 under
inference_mode, the text memory and every block's cross-attention K/V computed once per sample, the batch
[conditional; unconditional] evaluated as one batch of 2, v = v_u + s (v_c - v_u). fcm's figures come from
fcm_bench_flow (Google Benchmark), run here with OMP_NUM_THREADS matching its thread argument; its samples are
the pinned-weight ones (BM_FlowSample's third argument 1), which is what fcm::Model runs, with the kernel
this process chooses (the last argument 0) for fp32 and the AVX-512 BF16 kernel (4) for bf16.

--precision bf16 compares fcm's bf16 sampling (bf16 weights and activations, float sums) with torch's: the
network converted with .to(torch.bfloat16), inputs in bf16 (oneDNN's AVX-512 BF16 products on this CPU)."""
import argparse
import json
import math
import os
import statistics
import subprocess
import sys

import torch
import torch.nn.functional as F

from compare_torch import timeit  # bench/compare_torch.py: warm-up call, then the median of repetitions

D, HEADS, HIDDEN, DEPTH, LATENT, TEXT_DIM, FRAMES, TOKENS, STEPS, CFG = 512, 8, 2048, 15, 256, 512, 49, 32, 40, 2.0
EPS = 1e-6


def layer_norm(x):
    return F.layer_norm(x, (x.shape[-1],), eps=EPS)


def modulate(x, shift, scale):  # x [B, T, D], shift/scale [B, D]
    return x * (1 + scale[:, None, :]) + shift[:, None, :]


def rms(x, w):
    return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + EPS) * w


class Attention(torch.nn.Module):
    def __init__(self, qk_norm):
        super().__init__()
        self.hd = D // HEADS
        self.q, self.k, self.v, self.o = (torch.nn.Linear(D, D) for _ in range(4))
        self.qk_norm = qk_norm
        self.qw = torch.nn.Parameter(torch.ones(self.hd))
        self.kw = torch.nn.Parameter(torch.ones(self.hd))

    def heads(self, x):  # [B, T, D] -> [B, H, T, hd]
        return x.view(x.shape[0], x.shape[1], HEADS, self.hd).transpose(1, 2)

    def kv(self, memory):
        k, v = self.heads(self.k(memory)), self.heads(self.v(memory))
        return (rms(k, self.kw) if self.qk_norm else k), v

    def forward(self, x, kv=None):
        q = self.heads(self.q(x))
        if self.qk_norm:
            q = rms(q, self.qw)
        k, v = self.kv(x) if kv is None else kv
        a = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(self.hd), dim=-1)
        return self.o((a @ v).transpose(1, 2).reshape(x.shape))


class Mlp(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.fc1, self.fc2 = torch.nn.Linear(D, HIDDEN), torch.nn.Linear(HIDDEN, D)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class Orbit(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.adaln = torch.nn.Linear(D, 9 * D)
        self.sa, self.ca, self.mlp = Attention(True), Attention(True), Mlp()

    def forward(self, x, c, kv):
        m = self.adaln(F.silu(c)).chunk(9, dim=1)
        h = x + m[2][:, None] * self.sa(modulate(layer_norm(x), m[0], m[1]))
        h = h + m[5][:, None] * self.ca(modulate(layer_norm(h), m[3], m[4]), kv)
        return h + m[8][:, None] * self.mlp(modulate(layer_norm(h), m[6], m[7]))


class Nova(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.norm1, self.norm3 = torch.nn.LayerNorm(D, eps=EPS), torch.nn.LayerNorm(D, eps=EPS)
        self.adaln = torch.nn.Linear(D, 2 * D)
        self.sa, self.ca, self.mlp = Attention(False), Attention(False), Mlp()
        self.gate = torch.nn.Parameter(torch.zeros(D))

    def forward(self, x, c, kv):
        h = x + self.sa(self.norm1(x))
        shift, scale = self.adaln(F.silu(c)).chunk(2, dim=1)
        h = h + self.gate * self.ca(modulate(layer_norm(h), shift, scale), kv)
        return h + self.mlp(self.norm3(h))


class FlowNet(torch.nn.Module):
    def __init__(self, block):
        super().__init__()
        self.inp = torch.nn.Linear(LATENT, D)
        self.pos = torch.nn.Parameter(torch.zeros(1024, D))
        self.t1, self.t2 = torch.nn.Linear(D, 4 * D), torch.nn.Linear(4 * D, D)
        self.proj, self.norm = torch.nn.Linear(TEXT_DIM, D), torch.nn.LayerNorm(D, eps=EPS)
        self.s1, self.s2 = torch.nn.Linear(D, D), torch.nn.Linear(D, D)
        self.blocks = torch.nn.ModuleList([block() for _ in range(DEPTH)])
        self.final_adaln, self.final = torch.nn.Linear(D, 2 * D), torch.nn.Linear(D, LATENT)
        freqs = torch.exp(-math.log(10000.0) * torch.arange(D // 2, dtype=torch.float32) / (D // 2))
        self.register_buffer("freqs", freqs)

    def prepare(self, text):  # text [B, L, E] -> (memory K/V per block, pooled [B, D])
        memory = self.norm(self.proj(text))
        pooled = 0.02 * self.s2(F.silu(self.s1(memory.mean(1))))
        return [b.ca.kv(memory) for b in self.blocks], pooled

    def velocity(self, z, t, cond):  # z [B, n, latent], t [B, 1]
        kvs, pooled = cond
        a = 1000.0 * t * self.freqs[None]
        c = self.t2(F.silu(self.t1(torch.cat([torch.cos(a), torch.sin(a)], dim=1)))) + pooled
        h = self.inp(z) + self.pos[: z.shape[1]][None]
        for blk, kv in zip(self.blocks, kvs):
            h = blk(h, c, kv)
        shift, scale = self.final_adaln(F.silu(c)).chunk(2, dim=1)
        return self.final(modulate(layer_norm(h), shift, scale))

    def sample(self, text):  # text [1, L, E] -> z(1) [1, n, latent]
        cond = self.prepare(torch.cat([text, torch.zeros_like(text)]))
        z = torch.randn(1, FRAMES, LATENT, dtype=text.dtype)
        for i in range(STEPS):
            t = torch.full((2, 1), i / STEPS, dtype=text.dtype)
            v = self.velocity(torch.cat([z, z]), t, cond)
            z = z + (1.0 / STEPS) * (v[1:] + CFG * (v[:1] - v[1:]))
        return z


def randomize(net):
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for p in net.parameters():
            p.copy_(0.05 * torch.randn(p.shape, generator=g))


def torch_times(block, threads, reps, sample_reps, precision):
    """(velocity, sample) median seconds, measured in a child process whose OpenBLAS and OpenMP pools have
    `threads` threads: torch.set_num_threads alone leaves Debian's pthreads OpenBLAS at one thread per core."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), OPENBLAS_NUM_THREADS=str(threads))
    res = subprocess.run([sys.executable, __file__, "--torch-worker", block, str(threads), str(reps), str(sample_reps),
                          precision],
                         env=env, check=True, capture_output=True, text=True)
    return tuple(json.loads(res.stdout))


def torch_worker(block, threads, reps, sample_reps, precision):
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    dtype = torch.bfloat16 if precision == "bf16" else torch.float32
    net = FlowNet(Orbit if block == "orbit" else Nova)
    randomize(net)
    net.eval()
    net.to(dtype)
    text = torch.randn(1, TOKENS, TEXT_DIM, dtype=dtype)
    with torch.inference_mode():
        cond = net.prepare(torch.cat([text, torch.zeros_like(text)]))
        z2, t2 = torch.randn(2, FRAMES, LATENT, dtype=dtype), torch.full((2, 1), 0.5, dtype=dtype)
        vel = timeit(lambda: net.velocity(z2, t2, cond), min_time=0.5, repetitions=reps)
        smp = timeit(lambda: net.sample(text), min_time=0.0, repetitions=sample_reps)
    return vel, smp


def fcm_times(binary, threads, reps, sample_reps, precision):
    """{(block, 'velocity'|'euler'|'heun'): median seconds} from fcm_bench_flow at `threads`."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    out = {}
    # Samples with pinned weights, what fcm::Model runs (bench_flow.cpp's third argument); the last argument
    # is the kernel: 0 this process's fp32 choice, 4 the AVX-512 BF16 kernel.
    kernel = 4 if precision == "bf16" else 0
    for pattern, r in ((f"BM_FlowVelocity<.*>/{threads}/0/{kernel}/", reps),
                       (f"BM_FlowSample<.*>/{threads}/0/1/{kernel}/", sample_reps)):
        res = subprocess.run([binary, f"--benchmark_filter={pattern}", "--benchmark_format=json",
                              f"--benchmark_repetitions={r}",
                              f"--benchmark_report_aggregates_only={'true' if r > 1 else 'false'}"],
                             env=env, check=True, capture_output=True, text=True)
        # With one repetition Google Benchmark reports the run itself and no aggregates.
        wanted = "median" if r > 1 else None
        for b in json.loads(res.stdout)["benchmarks"]:
            if b.get("aggregate_name") != wanted:
                continue
            name = b["run_name"]
            block = "orbit" if "<Orbit" in name else "nova"
            kind = "velocity" if "Velocity" in name else ("euler" if "Euler" in name else "heun")
            scale = {"ms": 1e-3, "us": 1e-6, "ns": 1e-9, "s": 1.0}[b["time_unit"]]
            out[(block, kind)] = b["real_time"] * scale
    return out


def main():
    if len(sys.argv) == 7 and sys.argv[1] == "--torch-worker":
        print(json.dumps(torch_worker(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]), sys.argv[6])))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("binary")
    ap.add_argument("--rounds", type=int, default=3, help="fcm-then-torch rounds; medians over them")
    ap.add_argument("--repetitions", type=int, default=3, help="velocity repetitions per round")
    ap.add_argument("--sample-repetitions", type=int, default=1, help="sample repetitions per round")
    ap.add_argument("--blocks", default="orbit,nova")
    ap.add_argument("--precision", default="fp32", help="fp32, bf16 or fp32,bf16: a table for each")
    ap.add_argument("--json", help="also write every round's raw times (seconds) to this file")
    args = ap.parse_args()
    blocks = args.blocks.split(",")
    precisions = args.precision.split(",")
    if any(p not in ("fp32", "bf16") for p in precisions):
        ap.error(f"--precision {args.precision}: each must be fp32 or bf16")
    print(f"torch {torch.__version__}, OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE', '(unset)')}, "
          f"load {os.getloadavg()[0]:.2f}", flush=True)
    rounds = {p: [] for p in precisions}
    for r in range(args.rounds):
        for p in precisions:
            fcm = {th: fcm_times(args.binary, th, args.repetitions, args.sample_repetitions, p) for th in (1, 2)}
            tor = {(b, th): torch_times(b, th, args.repetitions, args.sample_repetitions, p)
                   for b in blocks for th in (1, 2)}
            rounds[p].append((fcm, tor))
        print(f"round {r + 1}/{args.rounds} done, load {os.getloadavg()[0]:.2f}", flush=True)
    print(f"load after {os.getloadavg()[0]:.2f}")

    def med(values):
        return statistics.median(values)

    for p in precisions:
        print(f"\n{p}:\n")
        print("| what | fcm 1T | fcm 2T | torch 1T | torch 2T | best torch / best fcm |")
        print("|---|---:|---:|---:|---:|---:|")
        for b in blocks:
            for kind, label, k in (("velocity", "one velocity eval (batch 2)", 0), ("euler", "40-step CFG Euler sample", 1)):
                f1 = med([fcm[1][(b, kind)] for fcm, _ in rounds[p]])
                f2 = med([fcm[2][(b, kind)] for fcm, _ in rounds[p]])
                t1 = med([tor[(b, 1)][k] for _, tor in rounds[p]])
                t2 = med([tor[(b, 2)][k] for _, tor in rounds[p]])
                ratio = med([min(tor[(b, 1)][k], tor[(b, 2)][k]) / min(fcm[1][(b, kind)], fcm[2][(b, kind)])
                             for fcm, tor in rounds[p]])
                unit, mul = ("ms", 1e3) if kind == "velocity" else ("s", 1.0)
                print(f"| {b} {label} | {f1 * mul:.3g} {unit} | {f2 * mul:.3g} {unit} | {t1 * mul:.3g} {unit} | "
                      f"{t2 * mul:.3g} {unit} | {ratio:.2f} |")
            for th in (1, 2):
                if (b, "heun") in rounds[p][0][0][th]:
                    print(f"| {b} 40-step CFG Heun sample (fcm only), {th}T | "
                          f"{med([fcm[th][(b, 'heun')] for fcm, _ in rounds[p]]):.3g} s | | | | |")
        print(f"\nper round, {p} 40-step CFG Euler sample, best fcm / best torch (s):")
        for n, (fcm, tor) in enumerate(rounds[p]):
            cells = [f"{b} {min(fcm[1][(b, 'euler')], fcm[2][(b, 'euler')]):.3g} / "
                     f"{min(tor[(b, 1)][1], tor[(b, 2)][1]):.3g}" for b in blocks]
            print(f"  round {n + 1}: " + ", ".join(cells))
    if args.json:
        raw = {p: [{"fcm": {f"{th}T {b} {kind}": v for th, d in fcm.items() for (b, kind), v in d.items()},
                    "torch": {f"{th}T {b} {kind}": v[i] for (b, th), v in tor.items()
                              for i, kind in enumerate(("velocity", "euler"))}}
                   for fcm, tor in rounds[p]] for p in precisions}
        with open(args.json, "w") as f:
            json.dump({"command": " ".join(sys.argv), "torch": torch.__version__, "seconds": raw}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
