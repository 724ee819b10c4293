#!/usr/bin/env python3
"""Foot skating of real Bandai-Namco clips and of what a model makes, before and after the foot clean-up
(docs/control.md "Feet that stay planted").

The measure is eval::foot_skating_ratio (include/fcm/eval/metrics.hpp): the fraction of frame steps in which
a toe (SMPL-22 joint 10 or 11) below 5 cm above the floor at both frames moves more than 2.5 cm in the ground
plane. The floor is the clip's lowest joint for real clips (HumanML3D's floor) and y = 0 for the model's
motion (its floor). Beside it: mean jerk (m/s^3, eval::mean_jerk), the largest frame-to-frame velocity change
of any joint (m/frame^2) and the mean depth below the floor of the lowest foot joint (m), so that the clean-up
is seen not to trade smoothness for planted feet.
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
ap.add_argument("--model", default="models/flowcomotion-small", help="run directory (default: the bundled model)")
ap.add_argument("--seeds", type=int, default=5)
ap.add_argument("--out", required=True)
a = ap.parse_args()
CLIPS = os.path.join(a.data_dir, "bandai", "dataset-1", "data")
MODEL = ["--model", a.model]


def skating(j, floor):
    f = j.reshape(len(j), 22, 3)[:, [10, 11], :]
    moved = np.linalg.norm(f[1:, :, [0, 2]] - f[:-1, :, [0, 2]], axis=2) > 0.025
    low = (f[1:, :, 1] - floor < 0.05) & (f[:-1, :, 1] - floor < 0.05)
    return float((moved & low).any(axis=1).mean())


def jerk(j):
    d3 = (j[3:] - j[:-3]) - 3 * (j[2:-1] - j[1:-2])
    return float(np.linalg.norm(d3.reshape(len(d3), 22, 3), axis=2).mean() * 20 ** 3)


def accel(j):
    return float(np.abs(j[2:] - 2 * j[1:-1] + j[:-2]).max())


def penetration(j, floor):
    low = j.reshape(len(j), 22, 3)[:, [7, 8, 10, 11], 1].min(axis=1)
    return float(np.maximum(0.0, floor - low).mean())


def measures(j, floor):
    return {"skating": skating(j, floor), "jerk": jerk(j), "max_accel": accel(j), "penetration": penetration(j, floor)}


def tool(*args):
    subprocess.run([a.binary, *args], check=True)


result = {"date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
          "definition": "eval::foot_skating_ratio: toe below 5 cm at both frames, > 2.5 cm per frame in the ground plane",
          "rows": {}}
rows = result["rows"]
with tempfile.TemporaryDirectory() as tmp:
    out = os.path.join(tmp, "m.npy")
    feats = os.path.join(tmp, "f.npy")

    def clip(name):
        tool("convert", "--to", "joints", "--skeleton", "bandai", os.path.join(CLIPS, name + ".bvh"), out)
        return np.load(out).astype(np.float64).reshape(-1, 66)

    def real(j):
        return measures(j, j.reshape(len(j), 22, 3)[:, :, 1].min())

    walks = [f"dataset-1_walk_{s}_{k}" for s in ("normal", "active") for k in ("001", "002")]
    standing = [f"dataset-1_{s}_{style}_001" for s in ("bow", "bye") for style in ("normal", "active", "tired")]
    rows["real walking (walk_normal/active 001-002)"] = [real(clip(n)) for n in walks]
    rows["real standing (bow, bye: normal, active, tired 001)"] = [real(clip(n)) for n in standing]
    # Where the sliding comes from: the representation round trip, the autoencoder, the generator.
    trip, recon = [], []
    for n in walks:
        bvh = os.path.join(CLIPS, n + ".bvh")
        tool("convert", "--to", "features", "--skeleton", "bandai", bvh, feats)
        tool("convert", "--to", "joints", feats, out)
        trip.append(real(np.load(out).astype(np.float64).reshape(-1, 66)))
        tool("reconstruct", *MODEL, "--skeleton", "bandai", bvh, out)
        recon.append(real(np.load(out).astype(np.float64).reshape(-1, 66)))
    rows["real walking, features and back (the representation)"] = trip
    rows["real walking, encoded and decoded by the model (the autoencoder)"] = recon

    # Why: the toes' swing peaks (highest point between two plantings of the contact channel) and the toes'
    # speed while their channel says planted, real walks against the decoder's generated walks.
    def diagnosis(j, f, floor):
        j = j.reshape(len(j), 22, 3)
        n = min(len(j), len(f))
        peaks, speeds = [], []
        for toe, ch in ((10, 260), (11, 262)):
            on = f[:n, ch] > 0.5
            speed = np.r_[0.0, np.linalg.norm(j[1:n, toe, [0, 2]] - j[:n - 1, toe, [0, 2]], axis=1)]
            speeds += list(speed[on])
            ends = [t for t in range(n - 1) if on[t] and not on[t + 1]]
            for b in ends:
                a_ = next((t for t in range(b + 1, n) if on[t]), None)
                if a_ is not None and a_ - b > 1:
                    peaks.append(float(j[b + 1:a_, toe, 1].max() - floor))
        return {"swing_peaks_m": [round(p, 3) for p in sorted(peaks)],
                "planted_toe_speed_median_m_per_frame": round(float(np.median(speeds)), 4)}

    diag = {}
    for n in walks[:3]:
        bvh = os.path.join(CLIPS, n + ".bvh")
        tool("convert", "--to", "features", "--skeleton", "bandai", bvh, feats)
        j = clip(n)
        diag[n] = diagnosis(j, np.load(feats), j.reshape(len(j), 22, 3)[:, :, 1].min())
    for seed in range(3):
        tool("generate", *MODEL, "--quiet", "--raw-feet", "--seed", str(seed), "--text", "a person walks forward",
             "--seconds", "6", "--out", out)
        tool("generate", *MODEL, "--quiet", "--features", "--seed", str(seed), "--text", "a person walks forward",
             "--seconds", "6", "--out", feats)
        diag[f"generated walk seed {seed}, as decoded"] = diagnosis(np.load(out).astype(np.float64), np.load(feats), 0.0)
    result["diagnosis"] = diag

    def both(label, args, part=slice(None), per=None, smooth=False):
        ways = [("as decoded", ["--raw-feet"]), ("cleaned", [])] + ([("cleaned and smoothed (--smooth 1.5)", ["--smooth", "1.5"])] if smooth else [])
        for feet, flag in ways:
            vals = []
            for seed in range(a.seeds):
                tool("generate", *MODEL, "--quiet", "--seed", str(seed), "--out", out, *args, *flag)
                j = np.load(out).astype(np.float64).reshape(-1, 66)[part]
                if per:
                    parts = [measures(j[i:i + per], 0.0) for i in range(0, len(j), per)]
                    vals.append({k: float(np.mean([p[k] for p in parts])) for k in parts[0]})
                else:
                    vals.append(measures(j, 0.0))
            rows[f"{label}, {feet}"] = vals

    both("generated \"a person walks forward\" 6 s", ["--text", "a person walks forward", "--seconds", "6"], smooth=True)
    both("generated \"a person bows\" 6 s", ["--text", "a person bows", "--seconds", "6"])
    walk = os.path.join(CLIPS, "dataset-1_walk_normal_001.bvh")
    # the continuation stands on the clip's floor: measured above the clip's lowest joint like the real rows
    for feet, flag in (("as decoded", ["--raw-feet"]), ("cleaned", [])):
        vals = []
        for seed in range(a.seeds):
            tool("generate", *MODEL, "--quiet", "--prefix", walk, "--skeleton", "bandai", "--text",
                 "a person walks forward", "--seconds", "3", "--seed", str(seed), "--out", out, *flag)
            j = np.load(out).astype(np.float64).reshape(-1, 66)
            floor = j[:130].reshape(130, 22, 3)[:, :, 1].min()
            vals.append(measures(j[130:], floor))
        rows[f"continuation of walk_normal_001, \"walks forward\" 3 s (the new frames), {feet}"] = vals
    both("60 s walk in six segments (mean of its six 10 s parts)",
         sum([["--segment", "a person walks forward", "10"]] * 6, []), per=200)

summary = {}
for k, vals in rows.items():
    summary[k] = {m: [round(v[m], 4) for v in vals] for m in vals[0]}
result["rows"] = summary
with open(a.out + ".tmp", "w") as f:
    json.dump(result, f, indent=1)
os.replace(a.out + ".tmp", a.out)
for k, v in result["diagnosis"].items():
    print(f"{k}: swing peaks {v['swing_peaks_m']}, planted toe speed {v['planted_toe_speed_median_m_per_frame']} m/frame")
for k, v in summary.items():
    print(f"{k}: skating median {np.median(v['skating']):.3f} ({min(v['skating']):.2f}-{max(v['skating']):.2f}), "
          f"jerk {np.median(v['jerk']):.0f}, max accel {np.median(v['max_accel']):.3f}, "
          f"penetration {np.median(v['penetration']) * 1000:.1f} mm")
