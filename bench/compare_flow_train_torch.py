"""One training step of the paper-size flow head against PyTorch, in one invocation: batch 64 x 49 latent
frames, 32 text tokens, the Orbit and the Nova network (15 blocks, d 512, 8 heads, MLP 2048, latent 256,
text 512), at 1 and 2 threads.

    /usr/bin/python3 bench/compare_flow_train_torch.py build-native/bench/fcm_bench_train \\
        [--rounds 3] [--repetitions 3] [--blocks orbit,nova] [--json FILE]

The step on both sides: a flow-matching pair (t ~ U(0, 1), z_t = t z1 + (1 - t) z0, target z1 - z0, each
sample's text zeroed with probability 0.1), the network's forward in training mode (dropout 0.1 on every
branch before its gate, the text conditioning included), the mean squared error, backward, AdamW. fcm's
figures come from fcm_bench_train (BM_FlowTrainStep, Google Benchmark) run with OMP_NUM_THREADS matching its
thread argument. The torch network is bench/compare_flow_torch.py's (written from docs/flow.md's
equations), in float32, with torch.optim.AdamW (foreach, torch's default on CPU). Rounds alternate the two so
that the machine's load hits both; the table gives medians over rounds, the ratio column is the median of the
per-round ratios of the best torch thread count to the best fcm one."""
import argparse
import json
import os
import statistics
import subprocess
import sys

import torch
import torch.nn.functional as F

import compare_flow_torch as net_def  # the same network as the sampling comparison
from compare_torch import timeit  # bench/compare_torch.py: warm-up call, then the median of repetitions

BATCH, P_DROP, P_UNCOND = 64, 0.1, 0.1


def train_forward(net, z, t, text):
    """FlowNet.velocity in training mode: the text side recomputed (it trains), dropout on every branch."""
    memory = net.norm(net.proj(text))
    pooled = 0.02 * net.s2(F.silu(net.s1(memory.mean(1))))
    a = 1000.0 * t * net.freqs[None]
    c = net.t2(F.silu(net.t1(torch.cat([torch.cos(a), torch.sin(a)], dim=1)))) + pooled
    h = net.inp(z) + net.pos[: z.shape[1]][None]
    for blk in net.blocks:
        kv = blk.ca.kv(memory)
        if isinstance(blk, net_def.Orbit):
            m = blk.adaln(F.silu(c)).chunk(9, dim=1)
            h = h + m[2][:, None] * F.dropout(blk.sa(net_def.modulate(net_def.layer_norm(h), m[0], m[1])), P_DROP)
            h = h + m[5][:, None] * F.dropout(blk.ca(net_def.modulate(net_def.layer_norm(h), m[3], m[4]), kv), P_DROP)
            h = h + m[8][:, None] * F.dropout(blk.mlp(net_def.modulate(net_def.layer_norm(h), m[6], m[7])), P_DROP)
        else:
            h = h + F.dropout(blk.sa(blk.norm1(h)), P_DROP)
            shift, scale = blk.adaln(F.silu(c)).chunk(2, dim=1)
            h = h + blk.gate * F.dropout(blk.ca(net_def.modulate(net_def.layer_norm(h), shift, scale), kv), P_DROP)
            h = h + F.dropout(blk.mlp(blk.norm3(h)), P_DROP)
    shift, scale = net.final_adaln(F.silu(c)).chunk(2, dim=1)
    return net.final(net_def.modulate(net_def.layer_norm(h), shift, scale))


def torch_worker(block, threads, reps):
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    net = net_def.FlowNet(net_def.Orbit if block == "orbit" else net_def.Nova)
    net_def.randomize(net)
    net.train()
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4)
    z1 = torch.randn(BATCH, net_def.FRAMES, net_def.LATENT)
    text = torch.randn(BATCH, net_def.TOKENS, net_def.TEXT_DIM)

    def step():
        z0, t = torch.randn_like(z1), torch.rand(BATCH, 1)
        keep = (torch.rand(BATCH, 1, 1) >= P_UNCOND).to(text.dtype)
        zt = t[:, :, None] * z1 + (1 - t[:, :, None]) * z0
        loss = F.mse_loss(train_forward(net, zt, t, text * keep), z1 - z0)
        opt.zero_grad(set_to_none=False)
        loss.backward()
        opt.step()

    return timeit(step, min_time=0.0, repetitions=reps)


def torch_time(block, threads, reps):
    """Median seconds per step in a child process whose OpenBLAS and OpenMP pools have `threads` threads."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), OPENBLAS_NUM_THREADS=str(threads))
    res = subprocess.run([sys.executable, __file__, "--torch-worker", block, str(threads), str(reps)], env=env,
                         check=True, capture_output=True, text=True)
    return json.loads(res.stdout)


def fcm_times(binary, threads, reps):
    """{block: median seconds per step} from fcm_bench_train at `threads`."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    res = subprocess.run([binary, f"--benchmark_filter=BM_FlowTrainStep<.*>/{threads}/",
                          "--benchmark_format=json", f"--benchmark_repetitions={reps}",
                          "--benchmark_report_aggregates_only=true"], env=env, check=True, capture_output=True,
                         text=True)
    out = {}
    for b in json.loads(res.stdout)["benchmarks"]:
        if b.get("aggregate_name") == "median":
            block = "orbit" if "Orbit" in b["run_name"] else "nova"
            out[block] = b["real_time"] * {"ms": 1e-3, "us": 1e-6, "ns": 1e-9, "s": 1.0}[b["time_unit"]]
    return out


def main():
    if len(sys.argv) == 5 and sys.argv[1] == "--torch-worker":
        print(json.dumps(torch_worker(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("binary")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repetitions", type=int, default=3, help="steps timed per side and round (after a warm-up)")
    ap.add_argument("--blocks", default="orbit,nova")
    ap.add_argument("--json", help="also write every round's raw times (seconds) to this file")
    args = ap.parse_args()
    blocks = args.blocks.split(",")
    print(f"torch {torch.__version__}, load {os.getloadavg()[0]:.2f}", flush=True)
    rounds = []
    for r in range(args.rounds):
        fcm = {th: fcm_times(args.binary, th, args.repetitions) for th in (1, 2)}
        tor = {(b, th): torch_time(b, th, args.repetitions) for b in blocks for th in (1, 2)}
        rounds.append((fcm, tor))
        print(f"round {r + 1}/{args.rounds} done, load {os.getloadavg()[0]:.2f}", flush=True)
    med = statistics.median
    print("\n| block | fcm 1T | fcm 2T | torch 1T | torch 2T | best torch / best fcm |")
    print("|---|---:|---:|---:|---:|---:|")
    for b in blocks:
        cells = [med([f[th][b] for f, _ in rounds]) for th in (1, 2)] + [med([t[(b, th)] for _, t in rounds]) for th in (1, 2)]
        ratio = med([min(t[(b, 1)], t[(b, 2)]) / min(f[1][b], f[2][b]) for f, t in rounds])
        print(f"| {b} | " + " | ".join(f"{c:.2f} s" for c in cells) + f" | {ratio:.2f} |")
    if args.json:
        raw = [{"fcm": {f"{th}T {b}": v for th, d in f.items() for b, v in d.items()},
                "torch": {f"{th}T {b}": v for (b, th), v in t.items()}} for f, t in rounds]
        with open(args.json, "w") as fh:
            json.dump({"command": " ".join(sys.argv), "torch": torch.__version__, "seconds_per_step": raw}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
