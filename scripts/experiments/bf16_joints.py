"""Joint differences of bf16 sampling against fp32 on real prompts: the first caption of the first N entries of
a HumanML3D-format test split, each generated with seeds 0-3 (one --batch 4 call per precision), 6 s motions.
Prints and writes per-motion max and mean |bf16 - fp32| over joints and frames (metres), and their summary.

    /usr/bin/python3 scripts/experiments/bf16_joints.py --binary build-native/examples/flowcomotion \\
        --model models/flowcomotion-small --data runs/bandai-hml [--prompts 48] [--json OUT]
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
ap.add_argument("--binary", required=True)
ap.add_argument("--model", required=True)
ap.add_argument("--data", required=True, help="HumanML3D-format root (test.txt, texts/)")
ap.add_argument("--prompts", type=int, default=48)
ap.add_argument("--json")
args = ap.parse_args()

with open(os.path.join(args.data, "test.txt")) as f:
    ids = [line.strip() for line in f if line.strip()]
prompts = []
for i in ids:
    with open(os.path.join(args.data, "texts", i + ".txt")) as f:
        caption = f.readline().split("#")[0].strip()
    if caption and caption not in prompts:
        prompts.append(caption)
    if len(prompts) == args.prompts:
        break

rows = []
with tempfile.TemporaryDirectory(prefix="fcm-bf16-") as tmp:
    for n, caption in enumerate(prompts):
        joints = {}
        for precision in ("fp32", "bf16"):
            out = os.path.join(tmp, f"{precision}.npy")
            subprocess.run([args.binary, "generate", "--model", args.model, "--text", caption, "--seconds", "6",
                            "--batch", "4", "--seed", "0", "--precision", precision, "--quiet", "--out", out],
                           check=True)
            joints[precision] = [np.load(os.path.join(tmp, f"{precision}_{k}.npy")) for k in range(4)]
        for k in range(4):
            d = np.abs(joints["bf16"][k] - joints["fp32"][k])
            rows.append({"caption": caption, "seed": k, "max_m": float(d.max()), "mean_m": float(d.mean())})
        print(f"{n + 1}/{len(prompts)} {caption!r}: max {max(r['max_m'] for r in rows[-4:]) * 1000:.2f} mm", flush=True)

maxes = np.array([r["max_m"] for r in rows])
means = np.array([r["mean_m"] for r in rows])
summary = {"motions": len(rows), "prompts": len(prompts),
           "max_m": {"median": float(np.median(maxes)), "p95": float(np.percentile(maxes, 95)), "max": float(maxes.max())},
           "mean_m": {"median": float(np.median(means)), "p95": float(np.percentile(means, 95)), "max": float(means.max())}}
print(json.dumps(summary, indent=1))
if args.json:
    with open(args.json, "w") as f:
        json.dump({"command": " ".join(sys.argv), "summary": summary, "motions": rows}, f, indent=1)
