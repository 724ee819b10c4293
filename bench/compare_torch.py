"""Side-by-side: runs fcm_bench and the same operations in PyTorch, in one invocation, on one thread each,
and prints medians and the ratio torch/fcm (> 1 means fcm is faster).

    /usr/bin/python3 bench/compare_torch.py build-native/bench/fcm_bench [--repetitions 5] [--threads 1]

Each row pairs a Google Benchmark name with a torch callable of the same shapes and arithmetic (forward, or
forward+saved-state backward where the name says Backward)."""
import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import torch

W, H = 512, 2048


def timeit(fn, min_time=0.2, repetitions=5):
    fn()
    runs = []
    for _ in range(repetitions):
        n, start = 0, time.perf_counter()
        while True:
            fn()
            n += 1
            el = time.perf_counter() - start
            if el >= min_time:
                break
        runs.append(el / n)
    return statistics.median(runs)


class QkNormAttention(torch.nn.Module):
    """The library's attention: separate q/k/v/out projections, per-head RMSNorm on q and k (SD3)."""

    def __init__(self, dim, heads, eps=1e-6):
        super().__init__()
        self.h, self.hd, self.eps = heads, dim // heads, eps
        self.q, self.k, self.v, self.o = (torch.nn.Linear(dim, dim) for _ in range(4))
        self.qw = torch.nn.Parameter(torch.ones(self.hd))
        self.kw = torch.nn.Parameter(torch.ones(self.hd))

    def rms(self, x, w):
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * w

    def forward(self, x, memory):
        b, tq, d = x.shape
        tk = memory.shape[1]
        q = self.rms(self.q(x).view(b, tq, self.h, self.hd), self.qw).transpose(1, 2)
        k = self.rms(self.k(memory).view(b, tk, self.h, self.hd), self.kw).transpose(1, 2)
        v = self.v(memory).view(b, tk, self.h, self.hd).transpose(1, 2)
        a = torch.softmax(q @ k.transpose(-1, -2) / self.hd ** 0.5, dim=-1)
        return self.o((a @ v).transpose(1, 2).reshape(b, tq, d))


def torch_cases():
    cases = {}
    g = torch.Generator().manual_seed(0)

    def rnd(*s, grad=False):
        t = torch.randn(*s, generator=g)
        return t.requires_grad_(grad)

    for rows in (49, 196):
        x = rnd(rows, W)
        lin = torch.nn.Linear(W, W)
        cases[f"BM_LinearForward/{rows}/{W}/{W}"] = lambda x=x, lin=lin: lin(x)
        xg = rnd(rows, W, grad=True)
        y = lin(xg)
        dy = torch.randn_like(y)
        cases[f"BM_LinearBackward/{rows}/{W}/{W}"] = lambda y=y, dy=dy, xg=xg, lin=lin: torch.autograd.grad(
            y, [xg] + list(lin.parameters()), dy, retain_graph=True)
        mlp = torch.nn.Sequential(torch.nn.Linear(W, H), torch.nn.GELU(approximate="tanh"), torch.nn.Linear(H, W))
        cases[f"BM_MlpForward/{rows}"] = lambda x=x, mlp=mlp: mlp(x)
        ym = mlp(xg)
        dym = torch.randn_like(ym)
        cases[f"BM_MlpBackward/{rows}"] = lambda ym=ym, dym=dym, xg=xg, mlp=mlp: torch.autograd.grad(
            ym, [xg] + list(mlp.parameters()), dym, retain_graph=True)
        ln = torch.nn.LayerNorm(W)
        cases[f"BM_LayerNormForward/{rows}"] = lambda x=x, ln=ln: ln(x)
        gelu = torch.nn.GELU(approximate="tanh")
        xh = rnd(rows, H)
        cases[f"BM_GeluTanhForward/{rows}"] = lambda xh=xh: gelu(xh)
        cases[f"BM_SiluForward/{rows}"] = lambda x=x: torch.nn.functional.silu(x)
    for rows in (49, 196):
        x = rnd(1, rows, W)
        mha = torch.nn.MultiheadAttention(W, 8, batch_first=True)
        if rows == 49:
            cases["BM_SelfAttentionForward/49/0"] = lambda x=x, mha=mha: mha(x, x, x, need_weights=False)
        qk = QkNormAttention(W, 8)
        cases[f"BM_SelfAttentionForward/{rows}/1"] = lambda x=x, qk=qk: qk(x, x)
        xg = rnd(1, rows, W, grad=True)
        ya = qk(xg, xg)
        dya = torch.randn_like(ya)
        cases[f"BM_SelfAttentionBackward/{rows}"] = lambda ya=ya, dya=dya, xg=xg, qk=qk: torch.autograd.grad(
            ya, [xg] + list(qk.parameters()), dya, retain_graph=True)
        memory = rnd(1, 32, W)
        cases[f"BM_CrossAttentionForward/{rows}"] = lambda x=x, m=memory, qk=qk: qk(x, m)
    conv = torch.nn.Conv1d(W, W, 4, stride=2, padding=1)
    xc = rnd(1, W, 196)
    cases["BM_Conv1dForward/196"] = lambda: conv(xc)
    xcg = rnd(1, W, 196, grad=True)
    yc = conv(xcg)
    dyc = torch.randn_like(yc)
    cases["BM_Conv1dBackward/196"] = lambda: torch.autograd.grad(yc, [xcg] + list(conv.parameters()), dyc,
                                                                 retain_graph=True)
    for rows, inn, out in ((49, W, W), (196, W, W), (49, W, H), (196, W, H), (196, H, W)):
        a, w = rnd(rows, inn), rnd(out, inn)
        cases[f"BM_Gemm_xWt/{rows}/{inn}/{out}"] = lambda a=a, w=w: a @ w.t()
    return cases


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("fcm_bench")
    ap.add_argument("--repetitions", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cases = torch_cases()
    names = "|".join(n.replace("/", "\\/").split("\\/")[0] for n in cases)
    out = subprocess.run([args.fcm_bench, f"--benchmark_filter=^({names})/", "--benchmark_format=json",
                          f"--benchmark_repetitions={args.repetitions}", "--benchmark_report_aggregates_only=true"],
                         check=True, capture_output=True, text=True).stdout
    fcm = {b["run_name"]: b["real_time"] * {"ns": 1e-9, "us": 1e-6, "ms": 1e-3}[b["time_unit"]]
           for b in json.loads(out)["benchmarks"] if b.get("aggregate_name") == "median"}
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), "
          f"OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE', '(unset)')}; "
          f"medians of {args.repetitions} repetitions each")
    print(f"| benchmark | fcm (us) | torch (us) | torch / fcm |")
    print(f"|---|---:|---:|---:|")
    for name, fn in cases.items():
        if name not in fcm:
            print(f"| {name} | missing | | |", file=sys.stderr)
            continue
        if "Backward" in name:
            t = timeit(fn, repetitions=args.repetitions)
        else:
            with torch.no_grad():
                t = timeit(fn, repetitions=args.repetitions)
        print(f"| {name} | {fcm[name] * 1e6:.1f} | {t * 1e6:.1f} | {t / fcm[name]:.2f} |")


if __name__ == "__main__":
    main()
