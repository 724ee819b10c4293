#!/usr/bin/env python3
"""Long motions of several prompts with a model (docs/control.md): 60 s of walking in six 10 s segments, and
60 s of six different prompts, per seed: the root height and the ground (the lowest joint, averaged) of each
10 s, and the largest velocity change at a join against the largest inside the pieces; and "walks forward" 5 s
then "walks backward" 5 s: metres travelled along the facing direction in each.
    /usr/bin/python3 scripts/experiments/sequences.py --binary build/examples/flowcomotion [--seeds 3] \\
        --out docs/results/control/sequences.json
"""
import argparse
import datetime
import json
import os
import subprocess
import tempfile

import numpy as np

from joint_measures import facing_yaw

ap = argparse.ArgumentParser()
ap.add_argument("--binary", required=True)
ap.add_argument("--model", default=None)
ap.add_argument("--seeds", type=int, default=3)
ap.add_argument("--out", required=True)
a = ap.parse_args()
WALK = [("a person walks forward", 10)] * 6
MIXED = [("a person walks forward", 10), ("a person turns left", 10), ("a person walks backward", 10),
         ("a person jumps", 10), ("a person waves both hands", 10), ("a person runs forward", 10)]


def generate(segments, seed, out):
    cmd = [a.binary, "generate", "--quiet", "--seed", str(seed), "--out", out]
    for text, secs in segments:
        cmd += ["--segment", text, str(secs)]
    if a.model:
        cmd += ["--model", a.model]
    subprocess.run(cmd, check=True)
    return np.load(out).astype(np.float64)


rows = []
with tempfile.TemporaryDirectory() as tmp:
    out = os.path.join(tmp, "m.npy")
    for name, segments in [("walk x 6", WALK), ("six prompts", MIXED)]:
        for seed in range(a.seeds):
            j = generate(segments, seed, out)
            per = [(i * 200, (i + 1) * 200) for i in range(6)]
            rows.append({"sequence": name, "seed": seed, "frames": len(j),
                         "root_height_per_10s": [round(float(j[s:e, 0, 1].mean()), 3) for s, e in per],
                         "ground_per_10s": [round(float(j[s:e, :, 1].min(axis=1).mean()), 3) for s, e in per],
                         "max_accel": round(float(np.abs(j[2:] - 2 * j[1:-1] + j[:-2]).max()), 3)})
    for seed in range(a.seeds):
        j = generate([("a person walks forward", 5), ("a person walks backward", 5)], seed, out)
        y = facing_yaw(j)
        step = np.diff(j[:, 0, :], axis=0)
        along = step[:, 0] * np.sin(y[:-1]) + step[:, 2] * np.cos(y[:-1])
        rows.append({"sequence": "forward 5 s, backward 5 s", "seed": seed,
                     "metres_along_facing": [round(float(along[:99].sum()), 2), round(float(along[99:].sum()), 2)]})
result = {"date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
          "model": a.model or "(the tool's default: models/flowcomotion-small)", "runs": rows}
with open(a.out + ".tmp", "w") as f:
    json.dump(result, f, indent=1)
os.replace(a.out + ".tmp", a.out)
for r in rows:
    print(r)
