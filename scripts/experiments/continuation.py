#!/usr/bin/env python3
"""Continuations of real Bandai-Namco clips with a model (docs/control.md): for each clip x prompt x seed, the
dominant turn of the new part (degrees, > 0 = left, eval/prompts.hpp's convention), the velocity change into
its first frame against the clip's own largest, and whether the clip's frames were kept bit for bit.
    /usr/bin/python3 scripts/experiments/continuation.py --binary build/examples/flowcomotion \\
        --data-dir ../shared/data [--model DIR] [--seeds 5] --out docs/results/control/continuation.json
"""
import argparse
import datetime
import json
import os
import subprocess
import tempfile

import numpy as np

from joint_measures import facing_yaw, max_accel

ap = argparse.ArgumentParser()
ap.add_argument("--binary", required=True)
ap.add_argument("--data-dir", required=True)
ap.add_argument("--model", default=None)
ap.add_argument("--seeds", type=int, default=5)
ap.add_argument("--seconds", type=float, default=3.0)
ap.add_argument("--out", required=True)
a = ap.parse_args()
CLIPS = ["dataset-1_walk_normal_001", "dataset-1_walk_active_001", "dataset-1_run_normal_001"]
PROMPTS = ["a person turns left", "a person turns right", "a person walks forward"]

rows = []
with tempfile.TemporaryDirectory() as tmp:
    for clip in CLIPS:
        bvh = os.path.join(a.data_dir, "bandai", "dataset-1", "data", clip + ".bvh")
        given_file = os.path.join(tmp, "given.npy")
        subprocess.run([a.binary, "convert", "--to", "joints", "--skeleton", "bandai", bvh, given_file], check=True)
        given = np.load(given_file)
        P = len(given)
        clip_accel = max(max_accel(given.astype(np.float64), t) for t in range(2, P))
        for text in PROMPTS:
            for seed in range(a.seeds):
                out = os.path.join(tmp, "c.npy")
                cmd = [a.binary, "generate", "--quiet", "--prefix", bvh, "--skeleton", "bandai", "--text", text,
                       "--seconds", str(a.seconds), "--seed", str(seed), "--out", out]
                if a.model:
                    cmd += ["--model", a.model]
                subprocess.run(cmd, check=True)
                c = np.load(out)
                c64 = c.astype(np.float64)
                y = facing_yaw(c64[P - 1:])
                y -= y[0]
                rows.append({"clip": clip, "prefix_frames": P, "prompt": text, "seed": seed,
                             "prefix_kept_bit_for_bit": bool(np.array_equal(c[:P], given)),
                             "dominant_turn_deg": round(float(np.degrees(y[np.argmax(np.abs(y))])), 1),
                             "seam_accel": round(max_accel(c64, P), 4), "clip_max_accel": round(clip_accel, 4),
                             "seam_ratio": round(max_accel(c64, P) / clip_accel, 3)})
summary = {}
for text in PROMPTS:
    turns = [r["dominant_turn_deg"] for r in rows if r["prompt"] == text]
    summary[text] = {"turn_deg_min": min(turns), "turn_deg_median": float(np.median(turns)), "turn_deg_max": max(turns)}
result = {"date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
          "model": a.model or "(the tool's default: models/flowcomotion-small)", "seconds": a.seconds,
          "prefix_kept_bit_for_bit": all(r["prefix_kept_bit_for_bit"] for r in rows),
          "seam_ratio_max": max(r["seam_ratio"] for r in rows),
          "seam_ratio_median": float(np.median([r["seam_ratio"] for r in rows])),
          "turns_by_prompt": summary, "runs": rows}
tmp_out = a.out + ".tmp"
with open(tmp_out, "w") as f:
    json.dump(result, f, indent=1)
os.replace(tmp_out, a.out)
print(json.dumps({k: v for k, v in result.items() if k != "runs"}, indent=1))
