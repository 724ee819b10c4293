"""The alpha-beta model of docs/distributed.md: the step time of data-parallel training on N machines for the
paper's sizes, from the gradient sizes and this host's collectives (fcm_bench_mpi's JSON), the one-machine
step times of docs/benchmarks.md, and two networks' typical latency / bandwidth. Writes JSON and prints the
markdown table.

    mpirun -np 2 build/bench/fcm_bench_mpi --benchmark_out=docs/results/distributed/collectives.json \\
        --benchmark_out_format=json --benchmark_repetitions=5 --benchmark_report_aggregates_only=true
    /usr/bin/python3 scripts/experiments/alpha_beta_model.py docs/results/distributed/collectives.json \\
        --json docs/results/distributed/alpha_beta.json

Per step, global batch B fixed (strong scaling), gradients of M bytes in buckets of b bytes (k = M / b):
    compute(N)   = C / N                       (C: the step's forward-backward on one machine, all its cores)
    update       = U                           (clip + AdamW + EMA: every rank does all of it)
    Ordered      = k (N - 1) alpha + (N - 1) M beta             (allgather: every rank receives every shard)
    Allreduce    = 2 k (N - 1) alpha + 2 (N - 1) / N M beta     (ring reduce-scatter + allgather)
Communication dominates from the N where it exceeds compute(N).
"""
import argparse
import json

ap = argparse.ArgumentParser()
ap.add_argument("collectives", help="fcm_bench_mpi --benchmark_out JSON")
ap.add_argument("--json", required=True)
ap.add_argument("--bucket-mib", type=float, default=4)
args = ap.parse_args()

bench = json.load(open(args.collectives))
rows = [b for b in bench["benchmarks"] if b.get("aggregate_name", "median") == "median" or "aggregate_name" not in b]
sizes = next(b for b in rows if b["name"].startswith("BM_PaperGradientSizes"))


def seconds(b):
    unit = {"ns": 1e-9, "us": 1e-6, "ms": 1e-3, "s": 1.0}[b["time_unit"]]
    return b["real_time"] * unit


def collective(name):
    out = {}
    for b in rows:
        if b["name"].startswith(name + "/") and b.get("aggregate_name") == "median":
            out[int(b["name"].split("/")[1])] = seconds(b)
    return out


gather, reduce = collective("BM_Allgather"), collective("BM_AllreduceFloat")
# This host (2 ranks, shared memory): alpha from the smallest message, beta from the largest message no
# larger than a bucket (what training sends; Open MPI's allreduce of 64 MiB here is 10x slower per byte).
bucket = args.bucket_mib * 1048576


def fit(times):
    small = min(times)
    large = max(n for n in times if n <= bucket)
    return times[small], (times[large] - times[small]) / (large - small), large


ga, gb, gsize = fit(gather)
ra, rb, rsize = fit(reduce)
host = {"alpha_s": ga, "beta_s_per_byte": gb, "beta_from_bytes": gsize, "allreduce_alpha_s": ra,
        "allreduce_beta_s_per_byte": rb, "allreduce_beta_from_bytes": rsize,
        "allgather_s": {str(k): v for k, v in sorted(gather.items())}, "allreduce_s": {str(k): v for k, v in sorted(reduce.items())}}

# One machine = this project's 2-core machine; step times of docs/benchmarks.md "Training steps" (2 threads,
# batch 64): the flow head 4.47-4.68 s (Orbit 4.68), the VAE stage 1 1.26 s (3.17 s with distillation).
# Stage 2 (decoder only) is not benchmarked at the paper's size: 0.29 x stage 1, the ratio of the two stages'
# compute in docs/results/distributed/scaling-*.json (27.5 / 94 ms), an estimate.
stages = {
    "stage 1 (with distillation)": {"params": sizes["stage1_params"], "compute_s": 3.17},
    "stage 2": {"params": sizes["stage2_params"], "compute_s": 0.29 * 1.26},
    "stage 3 (flow head)": {"params": sizes["stage3_flow_params"], "compute_s": 4.68},
}
networks = {
    "10 GbE (TCP)": {"alpha_s": 25e-6, "beta_s_per_byte": 1 / 1.1e9},
    "100 Gb/s InfiniBand": {"alpha_s": 2e-6, "beta_s_per_byte": 1 / 11e9},
    "this host, 2 ranks (measured)": {"alpha_s": host["alpha_s"], "beta_s_per_byte": host["beta_s_per_byte"]},
}
update_fraction = 0.05  # clip + AdamW + EMAs, every rank in full: ~5% of a one-machine step (bench_train's profile)
result = {"host": host, "stages": stages, "networks": networks, "bucket_mib": args.bucket_mib, "model": []}
for sname, st in stages.items():
    M = 4.0 * st["params"]
    k = max(1.0, M / (args.bucket_mib * 1048576))
    C, U = st["compute_s"] * (1 - update_fraction), st["compute_s"] * update_fraction
    for nname, net in networks.items():
        if nname.startswith("this host"):
            continue
        a, b = net["alpha_s"], net["beta_s_per_byte"]
        row = {"stage": sname, "network": nname, "gradient_MB": M / 1e6, "by_N": {}}
        dominate = {}
        for N in (1, 2, 4, 8, 16, 32, 64, 128):
            ordered = k * (N - 1) * a + (N - 1) * M * b
            ring = 2 * k * (N - 1) * a + 2 * (N - 1) / N * M * b
            comp = C / N
            row["by_N"][N] = {"compute_s": comp + U, "ordered_comm_s": ordered, "allreduce_comm_s": ring,
                              "step_ordered_s": comp + U + ordered, "step_allreduce_s": comp + U + ring}
            for mode, comm in (("ordered", ordered), ("allreduce", ring)):
                if mode not in dominate and N > 1 and comm > comp:
                    dominate[mode] = N
        row["communication_dominates_from_N"] = dominate
        result["model"].append(row)

with open(args.json, "w") as f:
    json.dump(result, f, indent=2)
print(f"host: alpha {host['alpha_s'] * 1e6:.1f} us, beta {host['beta_s_per_byte'] * 1e9:.3f} ns/B "
      f"({1 / host['beta_s_per_byte'] / 1e9:.1f} GB/s) allgather; allreduce alpha {host['allreduce_alpha_s'] * 1e6:.1f} us, "
      f"{1 / host['allreduce_beta_s_per_byte'] / 1e9:.1f} GB/s")
print("| stage | gradient | network | step, N = 1 | N = 8 ordered / allreduce | N = 32 ordered / allreduce | communication > compute from N (ordered / allreduce) |")
print("|---|---:|---|---:|---:|---:|---|")
for row in result["model"]:
    n1, n8, n32 = row["by_N"][1], row["by_N"][8], row["by_N"][32]
    dom = row["communication_dominates_from_N"]
    print(f"| {row['stage']} | {row['gradient_MB']:.0f} MB | {row['network']} | {n1['step_ordered_s']:.2f} s | "
          f"{n8['step_ordered_s']:.2f} / {n8['step_allreduce_s']:.2f} s | {n32['step_ordered_s']:.2f} / {n32['step_allreduce_s']:.2f} s | "
          f"{dom.get('ordered', '> 128')} / {dom.get('allreduce', '> 128')} |")
