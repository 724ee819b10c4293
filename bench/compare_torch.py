"""Side-by-side: runs fcm_bench and the same operations in PyTorch, in one invocation, on one thread each,
and prints medians and the ratio torch/fcm (> 1 means fcm is faster).

    /usr/bin/python3 bench/compare_torch.py build-native/bench/fcm_bench [--repetitions 5] [--threads 1]

Each row pairs a Google Benchmark name with a torch callable of the same shapes and arithmetic (forward, or
forward+saved-state backward where the name says Backward)."""
import argparse
import json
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
        cases[f"BM_LinearBackward/{rows}/{W}/{W}"] = lambda y=y, dy=dy, xg=xg: torch.autograd.grad(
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
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s); fcm_bench medians of {args.repetitions}")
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
