#!/usr/bin/env python3
"""Foot skating (eval/foot_skating.hpp's definition: a toe, SMPL-22 joint 10 or 11, less than 5 cm above the
clip's lowest joint that moves more than 2.5 cm in the ground plane from the previous frame; the fraction of
steps with one) of real Bandai-Namco clips and of what a model makes of them: plain generation, a continuation
of a real walk, and a 60 s walk in six segments (docs/control.md).
    /usr/bin/python3 scripts/experiments/foot_skating.py --binary build/examples/flowcomotion \\
        --data-dir ../shared/data --out docs/results/control/foot_skating.json
"""
import argparse
import datetime
import json
import os
import subprocess
import tempfile

import numpy as np

ap = argparse.ArgumentParser()
ap.add_argument("--binary", required=True)
ap.add_argument("--data-dir", required=True)
ap.add_argument("--seeds", type=int, default=5)
ap.add_argument("--out", required=True)
a = ap.parse_args()
CLIPS = os.path.join(a.data_dir, "bandai", "dataset-1", "data")


def skating(j, height=0.05, speed=0.025):
    ground = j[:, :, 1].min()
    feet = j[:, [10, 11], :]
    moved = np.linalg.norm(feet[1:, :, [0, 2]] - feet[:-1, :, [0, 2]], axis=2) > speed
    low = feet[1:, :, 1] - ground < height
    return float((moved & low).any(axis=1).mean())


def tool(*args):
    subprocess.run([a.binary, *args], check=True)


result = {"date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"), "rows": {}}
with tempfile.TemporaryDirectory() as tmp:
    out = os.path.join(tmp, "m.npy")

    def clip(name):
        tool("convert", "--to", "joints", "--skeleton", "bandai", os.path.join(CLIPS, name + ".bvh"), out)
        return np.load(out).astype(np.float64)

    rows = result["rows"]
    rows["real walking (walk_normal/active 001-002)"] = [
        skating(clip(f"dataset-1_walk_{s}_{k}")) for s in ("normal", "active") for k in ("001", "002")]
    rows["real standing (bow, bye: normal, active, tired 001)"] = [
        skating(clip(f"dataset-1_{s}_{style}_001")) for s in ("bow", "bye") for style in ("normal", "active", "tired")]
    for text in ("a person walks forward", "a person bows"):
        ratios = []
        for seed in range(a.seeds):
            tool("generate", "--quiet", "--text", text, "--seconds", "6", "--seed", str(seed), "--out", out)
            ratios.append(skating(np.load(out).astype(np.float64)))
        rows[f"generated \"{text}\" 6 s"] = ratios
    ratios = []
    walk = os.path.join(CLIPS, "dataset-1_walk_normal_001.bvh")
    for seed in range(a.seeds):
        tool("generate", "--quiet", "--prefix", walk, "--skeleton", "bandai", "--text", "a person walks forward",
             "--seconds", "3", "--seed", str(seed), "--out", out)
        ratios.append(skating(np.load(out).astype(np.float64)[130:]))
    rows["continuation of walk_normal_001, \"walks forward\" 3 s (the new frames)"] = ratios
    ratios = []
    for seed in range(a.seeds):
        tool("generate", "--quiet", "--seed", str(seed), "--out", out, *sum([["--segment", "a person walks forward", "10"]] * 6, []))
        j = np.load(out).astype(np.float64)
        # per 10 s, each on its own lowest point: over 60 s one dip of a foot would lift the whole clip's ground
        ratios.append(float(np.mean([skating(j[i * 200:(i + 1) * 200]) for i in range(6)])))
    rows["60 s walk in six segments (mean of its six 10 s parts)"] = ratios
for k in result["rows"]:
    result["rows"][k] = [round(r, 3) for r in result["rows"][k]]
with open(a.out + ".tmp", "w") as f:
    json.dump(result, f, indent=1)
os.replace(a.out + ".tmp", a.out)
for k, v in result["rows"].items():
    print(f"{k}: {v} (median {np.median(v):.3f})")
