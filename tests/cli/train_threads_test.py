"""`flowcomotion train --threads N` gives the same checkpoint bit for bit at any N, with the packed kernels and
with Eigen's product (FCM_ISA=scalar): the matrix products split whole output panels between threads, and a
panel's sums run in the same order whatever the split (include/fcm/core/matmul.hpp). Stages 1 and 3 of a
small config on real Bandai clips. Run by ctest:
    /usr/bin/python3 tests/cli/train_threads_test.py --binary build/examples/flowcomotion --data-dir ../shared/data
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile

ap = argparse.ArgumentParser()
ap.add_argument("--binary", required=True)
ap.add_argument("--data-dir", required=True)
args = ap.parse_args()
bandai = os.path.join(os.environ.get("FCM_DATA_DIR") or args.data_dir, "bandai")
if not os.path.isdir(bandai):
    sys.exit(f"FAIL: Bandai data '{bandai}' not found: set FCM_DATA_DIR")
failures = []
FILES = {1: ["model.safetensors", "optimizer.safetensors"], 3: ["model.safetensors", "optimizer.safetensors"]}


def train(cfg_path, out, stage, threads, isa):
    env = dict(os.environ)
    env.pop("FCM_ISA", None)
    if isa:
        env["FCM_ISA"] = isa
    cmd = [args.binary, "train", "--stage", str(stage), "--config", cfg_path, "--data", bandai, "--out", out,
           "--threads", str(threads)]
    p = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if p.returncode != 0:
        failures.append(f"{' '.join(cmd)} (FCM_ISA={isa}): exit {p.returncode}\n{p.stderr[-1500:]}")
    return p.returncode == 0


with tempfile.TemporaryDirectory() as tmp:
    here = os.path.dirname(os.path.abspath(__file__))
    cfg = json.load(open(os.path.join(here, "..", "..", "configs", "tiny.json")))
    cfg["optim"]["steps"] = 12
    cfg["data"]["max_clips"] = 4
    cfg["flow"]["optim"]["steps"] = 12
    # Wide enough that the products have several 32-column panels for the threads to share, and outputs past
    # 256 columns, so that Eigen's product (FCM_ISA=scalar) is split into chunks too.
    cfg["model"].update({"d_model": 96, "mlp_hidden": 320})
    cfg["flow"].update({"d_model": 96, "mlp_ratio": 4})
    cfg_path = os.path.join(tmp, "cfg.json")
    json.dump(cfg, open(cfg_path, "w"))
    for isa in (None, "scalar"):
        runs = {}
        for threads in (1, 2, 3):
            out = os.path.join(tmp, f"{isa}-{threads}")
            if threads > 1 and 1 in runs:  # stage 3 reads stage 1 frozen: start every run from the same one
                os.makedirs(out)
                shutil.copytree(os.path.join(runs[1], "stage1"), os.path.join(out, "stage1"))
                shutil.copy(os.path.join(runs[1], "config.json"), out)
                for f in os.listdir(runs[1]):
                    if f not in ("stage1", "stage3", "config.json"):
                        src = os.path.join(runs[1], f)
                        (shutil.copytree if os.path.isdir(src) else shutil.copy)(src, os.path.join(out, f))
            stages = (1, 3) if threads == 1 else (3,)
            ok = all(train(cfg_path, out, s, threads, isa) for s in stages)
            if threads > 1 and ok:  # stage 1 again at this thread count, into a fresh directory
                ok = train(cfg_path, os.path.join(tmp, f"{isa}-{threads}-s1"), 1, threads, isa)
            if ok:
                runs[threads] = out
        if len(runs) != 3:
            continue
        for threads in (2, 3):
            for stage in (1, 3):
                base = runs[1]
                other = os.path.join(tmp, f"{isa}-{threads}-s1") if stage == 1 else runs[threads]
                for f in FILES[stage]:
                    a = open(os.path.join(base, f"stage{stage}", f), "rb").read()
                    b = open(os.path.join(other, f"stage{stage}", f), "rb").read()
                    if a != b:
                        failures.append(f"FCM_ISA={isa or '(default)'}: stage {stage} {f} at --threads {threads} "
                                        f"differs from --threads 1")
        print(f"FCM_ISA={isa or '(default)'}: stages 1 and 3 at 1, 2 and 3 threads compared")

for f in failures:
    print("FAIL:", f)
if failures:
    sys.exit(1)
print("OK: the checkpoints are bit-identical at 1, 2 and 3 threads, packed kernels and Eigen's product")
