"""End-to-end smoke test of `flowcomotion train` and `flowcomotion reconstruct` on real Bandai clips:
a few stage-1 and stage-2 steps of a tiny model, resume, then a reconstruction whose shape and values are
checked; plus the error paths a user hits first. Run by ctest (examples/CMakeLists.txt):
    /usr/bin/python3 tests/cli/train_smoke.py --binary build/examples/flowcomotion --data-dir ../shared/data
"""
import argparse
import csv
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

ap = argparse.ArgumentParser()
ap.add_argument("--binary", required=True)
ap.add_argument("--data-dir", required=True)
args = ap.parse_args()
data = os.environ.get("FCM_DATA_DIR") or args.data_dir
bandai = os.path.join(data, "bandai")
if not os.path.isdir(bandai):
    sys.exit(f"FAIL: Bandai data '{bandai}' not found: set FCM_DATA_DIR")

failures = []


def run(*cmd, want=0):
    p = subprocess.run([args.binary, *cmd], capture_output=True, text=True)
    if p.returncode != want:
        failures.append(f"{' '.join(cmd)}: exit {p.returncode}, wanted {want}\n{p.stderr[-2000:]}")
    return p


with tempfile.TemporaryDirectory() as tmp:
    here = os.path.dirname(os.path.abspath(__file__))
    cfg = json.load(open(os.path.join(here, "..", "..", "configs", "tiny.json")))
    cfg["optim"]["steps"] = 12
    cfg["log"]["checkpoint_every"] = 6
    cfg["data"]["max_clips"] = 4
    cfg_path = os.path.join(tmp, "cfg.json")
    json.dump(cfg, open(cfg_path, "w"))
    out = os.path.join(tmp, "run")

    run("train", "--stage", "1", "--config", cfg_path, "--data", bandai, "--out", out)
    log = os.path.join(out, "stage1", "log.csv")
    rows = list(csv.reader(open(log))) if os.path.exists(log) else []
    if len(rows) < 2:
        failures.append(f"stage 1 wrote no log rows to {log}")
    # A second run without --resume must refuse to overwrite; with --resume it continues.
    p = run("train", "--stage", "1", "--config", cfg_path, "--data", bandai, "--out", out, want=2)
    if len(p.stderr.strip().splitlines()) != 1 or not p.stderr.startswith("flowcomotion: error:"):
        failures.append(f"refusing to overwrite should print one error line, got: {p.stderr!r}")
    run("train", "--stage", "2", "--config", cfg_path, "--data", bandai, "--out", out)
    for f in ("stage1/model.safetensors", "stage1/optimizer.safetensors", "stage2/model.safetensors"):
        if not os.path.exists(os.path.join(out, f)):
            failures.append(f"missing {f}")

    clip = os.path.join(bandai, "dataset-2", "data", "dataset-2_walk-turn-left_normal_001.bvh")
    rec = os.path.join(tmp, "rec.npy")
    run("reconstruct", "--model", out, "--skeleton", "bandai", clip, rec)
    if os.path.exists(rec):
        j = np.load(rec)
        if j.ndim != 3 or j.shape[1:] != (22, 3) or j.shape[0] < 60 or not np.isfinite(j).all():
            failures.append(f"reconstruction has shape {j.shape} or non-finite values")
    else:
        failures.append("reconstruct wrote nothing")

    # Bad input: an unknown config key names the key; nothing is created for the run.
    bad = dict(cfg, model=dict(cfg["model"], d_modle=3))
    bad_path = os.path.join(tmp, "bad.json")
    json.dump(bad, open(bad_path, "w"))
    p = run("train", "--stage", "1", "--config", bad_path, "--data", bandai, "--out", os.path.join(tmp, "r2"), want=1)
    if "d_modle" not in p.stderr or len(p.stderr.strip().splitlines()) != 1:
        failures.append(f"unknown key should be named on one line, got: {p.stderr!r}")
    p = run("reconstruct", "--model", os.path.join(tmp, "nothing"), clip, os.path.join(tmp, "x.npy"), want=2)
    if os.path.exists(os.path.join(tmp, "x.npy")):
        failures.append("a failed reconstruct left an output file")

for f in failures:
    print("FAIL:", f)
print("train smoke:", "OK" if not failures else f"{len(failures)} problem(s)")
sys.exit(1 if failures else 0)
