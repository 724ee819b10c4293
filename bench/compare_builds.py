"""The portable build against the native one, in one invocation: how much of -march=native's speed the
run-time kernel choice gives a build without it (and what FCM_ISA=avx2 / scalar give, for the kernels' own
factors). Two measurements, alternated in rounds so that a change of the machine's load hits every build:

  * `flowcomotion generate` with the bundled model (6 s of motion, its own steps and solver), the sampling
    time it prints (text encoding and decoding excluded), at 1 thread;
  * `fcm_bench_flow`'s paper-size 40-step CFG Euler sample (Orbit, pinned weights, 2 threads split by
    samples, the process's kernel choice: BM_FlowSample<Orbit, Euler>/2/0/1/0).

    /usr/bin/python3 bench/compare_builds.py --portable build --native build-native [--rounds 5] [--json OUT]

Each build directory must hold examples/flowcomotion and bench/fcm_bench_flow (cmake --build DIR --target
flowcomotion fcm_bench_flow). Rows: portable (the CPU's best kernel), portable with FCM_ISA=avx2, portable with
FCM_ISA=scalar (Eigen's product as compiled: what the portable build ran before), native. Medians over the
rounds; ratios are medians of per-round ratios."""
import argparse
import json
import os
import re
import statistics
import subprocess
import sys

PROMPT = "a person walks forward, then turns left"


def generate_seconds(build, isa, repeats):
    """Median sampling seconds of `repeats` generate calls (the timing line's 'sampling X s')."""
    env = dict(os.environ)
    env.pop("FCM_ISA", None)
    if isa:
        env["FCM_ISA"] = isa
    times = []
    for _ in range(repeats):
        p = subprocess.run([os.path.join(build, "examples", "flowcomotion"), "generate", "--text", PROMPT,
                            "--seconds", "6", "--out", "/tmp/fcm-compare-builds.npy"],
                           capture_output=True, text=True, env=env, check=True)
        m = re.search(r"sampling ([0-9.]+) s", p.stderr)
        if not m:
            sys.exit(f"no sampling time in: {p.stderr}")
        times.append(float(m.group(1)))
    return statistics.median(times)


def sample_seconds(build, isa):
    """One paper-size 40-step CFG Euler sample (Orbit, pinned, 2 threads), seconds."""
    env = dict(os.environ, OMP_NUM_THREADS="2")
    env.pop("FCM_ISA", None)
    if isa:
        env["FCM_ISA"] = isa
    p = subprocess.run([os.path.join(build, "bench", "fcm_bench_flow"),
                        "--benchmark_filter=BM_FlowSample<Orbit, fcm::Euler<float>>/2/0/1/0/",
                        "--benchmark_format=json"], capture_output=True, text=True, env=env, check=True)
    runs = [b for b in json.loads(p.stdout)["benchmarks"] if b.get("run_type") == "iteration"]
    if len(runs) != 1:
        sys.exit(f"expected one BM_FlowSample run, got {len(runs)}")
    scale = {"ms": 1e-3, "us": 1e-6, "ns": 1e-9, "s": 1.0}[runs[0]["time_unit"]]
    return runs[0]["real_time"] * scale


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--portable", required=True, help="build directory without -march (the default preset)")
    ap.add_argument("--native", required=True, help="build directory with -march=native (the native preset)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--generate-repeats", type=int, default=5, help="generate calls per row and round (median)")
    ap.add_argument("--json", help="write every round's raw seconds here")
    args = ap.parse_args()
    rows = [("portable", args.portable, None), ("portable FCM_ISA=avx2", args.portable, "avx2"),
            ("portable FCM_ISA=scalar", args.portable, "scalar"), ("native", args.native, None)]
    print(f"load {os.getloadavg()[0]:.2f}", flush=True)
    rounds = []
    for r in range(args.rounds):
        rounds.append({name: {"generate": generate_seconds(build, isa, args.generate_repeats),
                              "paper_sample": sample_seconds(build, isa)} for name, build, isa in rows})
        print(f"round {r + 1}/{args.rounds} done, load {os.getloadavg()[0]:.2f}", flush=True)

    med = statistics.median
    print("\n| build | bundled model, 6 s of motion: sampling | vs native | paper size, 40-step CFG Euler, 2 threads | vs native |")
    print("|---|---:|---:|---:|---:|")
    for name, _, _ in rows:
        g = med([x[name]["generate"] for x in rounds])
        s = med([x[name]["paper_sample"] for x in rounds])
        gr = med([x[name]["generate"] / x["native"]["generate"] for x in rounds])
        sr = med([x[name]["paper_sample"] / x["native"]["paper_sample"] for x in rounds])
        print(f"| {name} | {g * 1e3:.1f} ms | {gr:.2f} | {s:.2f} s | {sr:.2f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"command": " ".join(sys.argv), "rounds": rounds}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
