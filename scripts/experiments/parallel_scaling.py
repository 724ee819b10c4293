"""Data-parallel training on this machine: 1 process x 1 thread, 1 process x 2 threads and 2 ranks x 1 thread
(mpirun), for stages 1, 2 and 3 of a config, with the time of each part of a data-parallel step
(docs/distributed.md). Writes raw JSON.

    /usr/bin/python3 scripts/experiments/parallel_scaling.py --binary build/examples/flowcomotion \\
        --data ../shared/data/bandai --config configs/flowcomotion-small.json --steps 30 \\
        --json docs/results/distributed/scaling.json

Steps/s is measured between the first and the last logged step (the first step, which allocates, and the
start-up are left out); the ranks' parts of a step come from the progress lines' [shards ...] field.
"""
import argparse
import json
import os
import platform
import re
import shutil
import statistics
import subprocess
import tempfile
import time

ap = argparse.ArgumentParser()
ap.add_argument("--binary", required=True)
ap.add_argument("--data", required=True)
ap.add_argument("--config", required=True)
ap.add_argument("--steps", type=int, default=30)
ap.add_argument("--max-clips", type=int, default=200)
ap.add_argument("--json", required=True)
ap.add_argument("--mpirun", default=shutil.which("mpirun") or "mpirun")
args = ap.parse_args()
MPI_ENV = {"OMPI_ALLOW_RUN_AS_ROOT": "1", "OMPI_ALLOW_RUN_AS_ROOT_CONFIRM": "1",
           "OMPI_MCA_btl_vader_single_copy_mechanism": "none"}
LINE = re.compile(r"stage (\d) step (\d+)/\d+ .*?(?:\[shards (\d+): compute ([\d.]+) ms, wait \+ records ([\d.]+) ms, "
                  r"gradients ([\d.]+) ms\])?$")


def train(run_dir, stage, ranks, threads, cfg_path):
    cmd = [args.binary, "train", "--stage", str(stage), "--config", cfg_path, "--data", args.data, "--out", run_dir,
           "--threads", str(threads)]
    if ranks > 1:
        cmd = [args.mpirun, "-np", str(ranks), "--bind-to", "core", *cmd]
    t0 = time.time()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=dict(os.environ, **MPI_ENV))
    stamps, parts = [], []
    for line in p.stderr:
        m = LINE.search(line.strip())
        if m and int(m.group(1)) == stage:
            stamps.append((int(m.group(2)), time.time()))
            if m.group(3):
                parts.append([float(m.group(i)) for i in (4, 5, 6)])
    if p.wait() != 0:
        raise SystemExit(f"{' '.join(cmd)}: exit {p.returncode}")
    (s0, t_first), (s1, t_last) = stamps[0], stamps[-1]
    out = {"command": " ".join(cmd), "steps_per_s": (s1 - s0) / (t_last - t_first), "wall_s": time.time() - t0}
    if parts:
        for i, name in enumerate(("compute_ms", "wait_and_records_ms", "gradients_ms")):
            out[name + "_median"] = statistics.median(x[i] for x in parts[1:] or parts)
    return out


cfg = json.load(open(args.config))
for optim in (cfg["optim"], cfg["flow"]["optim"]):  # the config's sizes, a short schedule
    optim["steps"] = args.steps
    optim["warmup_steps"] = min(optim.get("warmup_steps", 0), args.steps // 3)
cfg["data"]["max_clips"] = args.max_clips
cfg["log"] = {"every": 1, "checkpoint_every": 0}
cfg["flow"]["eval_every"] = 0
results = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "machine": platform.processor() or platform.machine(),
           "cpus": os.cpu_count(), "config": args.config, "steps": args.steps, "max_clips": args.max_clips,
           "load_before": os.getloadavg(), "runs": {}}
with tempfile.TemporaryDirectory() as tmp:
    cfg_path = os.path.join(tmp, "cfg.json")
    json.dump(cfg, open(cfg_path, "w"))
    base = os.path.join(tmp, "base")
    # stage 1 once to make the run every variant of stages 2 and 3 starts from (and the feature cache)
    results["runs"]["stage1 1x1"] = train(base, 1, 1, 1, cfg_path)
    for stage in (1, 2, 3):
        for name, ranks, threads in (("1x1", 1, 1), ("1x2", 1, 2), ("2x1", 2, 1)):
            if stage == 1 and name == "1x1":
                continue
            run_dir = os.path.join(tmp, f"s{stage}-{name}")
            os.makedirs(run_dir)
            for f in os.listdir(base):
                src = os.path.join(base, f)
                if f.startswith("stage") and int(f[5:]) >= stage:
                    continue
                (shutil.copytree if os.path.isdir(src) else shutil.copy)(src, os.path.join(run_dir, f))
            results["runs"][f"stage{stage} {name}"] = train(run_dir, stage, ranks, threads, cfg_path)
            print(f"stage {stage} {name}: {results['runs'][f'stage{stage} {name}']}", flush=True)
        if stage == 2:  # stage 3's variants start from the one-process stage 2
            shutil.copytree(os.path.join(tmp, "s2-1x1", "stage2"), os.path.join(base, "stage2"))
results["load_after"] = os.getloadavg()
os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
with open(args.json, "w") as f:
    json.dump(results, f, indent=2)
print(json.dumps(results, indent=2))
