"""End-to-end test of `flowcomotion train-evaluator` and `flowcomotion evaluate-generation`.

Real Bandai takes of three contents (walk, run, raise both hands) become a HumanML3D-format folder (generic
preset, one plain caption per content); a tiny evaluator is trained on its train split by the tool; the bundled
model is evaluated on the test split (2 replications, R-precision batches of 8, 2 solver steps: a smoke run of
every part). Checked: the JSON's keys and ranges, the evaluator's sha256, determinism for a fixed seed, that
the Real row's R-precision (top-3) is well above chance with the true captions and falls below it when the
captions are shuffled between clips (so the metric can fail), and the error paths. Run by ctest (examples/CMakeLists.txt):
    /usr/bin/python3 tests/cli/test_evaluate_generation.py --binary build/examples/flowcomotion --data-dir ../shared/data
"""
import argparse
import hashlib
import json
import os
import random
import shutil
import subprocess
import sys
import tempfile

ap = argparse.ArgumentParser()
ap.add_argument("--binary", required=True)
ap.add_argument("--data-dir", required=True)
args = ap.parse_args()
data = os.path.abspath(os.environ.get("FCM_DATA_DIR") or args.data_dir)
clips_dir = os.path.join(data, "bandai", "dataset-2", "data")
if not os.path.isdir(clips_dir):
    sys.exit(f"FAIL: Bandai data '{clips_dir}' not found: set FCM_DATA_DIR")

failures = []
CONTENTS = {"walk": "a person walks forward", "run": "a person runs forward",
            "raise-up-both-hands": "a person raises both hands"}


def run(*cmd, want=0):
    p = subprocess.run([args.binary, *cmd], capture_output=True, text=True)
    if p.returncode != want:
        failures.append(f"{' '.join(cmd)}: exit {p.returncode}, wanted {want}\n{p.stderr[-2000:]}")
    return p


def expect_error(what, cmd, code, needle):
    p = run(*cmd, want=code)
    last = p.stderr.strip().splitlines()[-1] if p.stderr.strip() else ""
    if not last.startswith("flowcomotion: error:") or needle not in last:
        failures.append(f"{what}: expected an error naming {needle!r}, got {p.stderr[-600:]!r}")


def stable(j):
    j = dict(j)
    for k in ("seconds_per_sample", "seconds_total"):
        j.pop(k)
    return j


with tempfile.TemporaryDirectory() as tmp:
    src = os.path.join(tmp, "bvh")
    os.makedirs(src)
    captions = {}
    for content, text in CONTENTS.items():
        takes = sorted(f for f in os.listdir(clips_dir) if f.startswith(f"dataset-2_{content}_") and f.endswith(".bvh"))
        for k, f in enumerate(takes[:36]):
            stem = f[:-4]
            os.symlink(os.path.join(clips_dir, f), os.path.join(src, f))
            captions[stem] = {"captions": [text], "split": "test" if k % 3 == 0 else "train"}
    with open(os.path.join(tmp, "captions.json"), "w") as f:
        json.dump(captions, f)
    hml = os.path.join(tmp, "hml")
    run("prepare-dataset", "--preset", "generic", "--source", src, "--captions", os.path.join(tmp, "captions.json"),
        "--out", hml)

    cfg = {"seed": 1,
           "model": {"movement_hidden": 32, "movement_latent": 32, "motion_hidden": 32, "text_hidden": 16,
                     "coemb": 16, "word_dim": 8},
           "optim": {"lr": 2e-3, "min_lr": 2e-3, "warmup_steps": 0, "steps": 150, "clip": 0.0},
           "log": {"every": 50, "checkpoint_every": 0}, "batch_size": 16, "margin": 3.0}
    cfg_path = os.path.join(tmp, "evaluator.json")
    with open(cfg_path, "w") as f:
        json.dump(cfg, f)
    ev = os.path.join(tmp, "ev")
    run("train-evaluator", "--config", cfg_path, "--data", hml, "--out", ev)
    for name in ("evaluator.json", "evaluator.safetensors", "vocabulary.txt", "mean.npy", "std.npy", "log.csv",
                 "train_config.json", os.path.join("checkpoint", "model.safetensors")):
        if not os.path.exists(os.path.join(ev, name)):
            failures.append(f"train-evaluator did not write {name}")
    if failures:
        sys.exit("FAIL:\n" + "\n".join(failures))

    common = ["--evaluator", ev, "--replications", "2", "--batch", "8", "--steps", "2", "--mm-captions", "2",
              "--mm-repeats", "11", "--quiet"]
    out1, out2 = os.path.join(tmp, "r1.json"), os.path.join(tmp, "r2.json")
    run("evaluate-generation", "--data", hml, "--json", out1, *common)
    run("evaluate-generation", "--data", hml, "--json", out2, *common)
    if failures:
        sys.exit("FAIL:\n" + "\n".join(failures))
    j1, j2 = json.load(open(out1)), json.load(open(out2))
    if stable(j1) != stable(j2):
        failures.append("evaluate-generation with the same seed gave different results")
    keys = ["fid", "r_precision_top1", "r_precision_top2", "r_precision_top3", "mm_dist", "diversity", "mmodality",
            "foot_skating_ratio", "floor_penetration_m", "floor_penetration_ratio", "jerk_m_per_s3"]
    for row in ("real", "generated"):
        for k in keys:
            v = j1[row].get(k, "missing")
            if row == "real" and k == "mmodality":
                if v is not None:
                    failures.append("the Real row has an MModality")
                continue
            if not (isinstance(v, dict) and set(v) == {"mean", "ci95"}):
                failures.append(f"{row}.{k} = {v!r}, expected {{mean, ci95}}")
                continue
            if not v["ci95"] >= 0:
                failures.append(f"{row}.{k}: negative CI")
        r = [j1[row][f"r_precision_top{k}"]["mean"] for k in (1, 2, 3)]
        if not (0 <= r[0] <= r[1] <= r[2] <= 1):
            failures.append(f"{row}: R-precision {r} not cumulative in [0, 1]")
        if not j1[row]["fid"]["mean"] >= 0:
            failures.append(f"{row}: negative FID")
    want_sha = hashlib.sha256(open(os.path.join(ev, "evaluator.safetensors"), "rb").read()).hexdigest()
    if j1["evaluator"]["sha256"] != want_sha:
        failures.append(f"evaluator sha256 {j1['evaluator']['sha256']} != {want_sha}")
    s = j1["samples"]
    if s["replications"] != 2 or s["per_replication"] % 8 != 0 or s["generated_motions"] != 2 * (s["per_replication"] + 22):
        failures.append(f"unexpected sample counts {s}")

    # The same folder with the captions shuffled between clips: the Real row must fall to chance (1/8).
    shuffled = os.path.join(tmp, "hml-shuffled")
    shutil.copytree(hml, shuffled, symlinks=True)
    names = sorted(os.listdir(os.path.join(hml, "texts")))
    texts = [open(os.path.join(hml, "texts", n)).read() for n in names]
    rng = random.Random(7)
    for _ in range(100):  # a permutation that moves every caption to a clip of another content
        perm = list(range(len(names)))
        rng.shuffle(perm)
        if all(texts[p] != texts[i] for i, p in enumerate(perm)):
            break
    for i, n in enumerate(names):
        with open(os.path.join(shuffled, "texts", n), "w") as f:
            f.write(texts[perm[i]])
    out3 = os.path.join(tmp, "r3.json")
    run("evaluate-generation", "--data", shuffled, "--json", out3, *common)
    if os.path.exists(out3):
        # Top-3, not top-1: a batch of 8 from 3 contents holds ~2.7 clips per caption, so even a perfect
        # evaluator ranks its own clip first only ~0.36 of the time, but within the first 3 ~0.75.
        true_r3 = j1["real"]["r_precision_top3"]["mean"]
        shuf_r3 = json.load(open(out3))["real"]["r_precision_top3"]["mean"]
        if not (true_r3 > 0.55 and shuf_r3 < 0.45 and true_r3 > shuf_r3 + 0.2):
            failures.append(f"Real R@3: {true_r3} with true captions, {shuf_r3} shuffled (chance 0.375)")
        print(f"Real R@3 {true_r3:.3f} with the true captions, {shuf_r3:.3f} shuffled")

    expect_error("no evaluator", ["evaluate-generation", "--data", hml, "--evaluator", os.path.join(tmp, "nope")], 2,
                 "--evaluator")
    expect_error("too few repeats", ["evaluate-generation", "--data", hml, "--evaluator", ev, "--mm-repeats", "5"], 2,
                 "--mm-repeats")
    expect_error("json extension", ["evaluate-generation", "--data", hml, "--evaluator", ev, "--json",
                                    os.path.join(tmp, "x.txt")], 2, ".json")
    expect_error("split smaller than a batch", ["evaluate-generation", "--data", hml, "--evaluator", ev,
                                                "--batch", "64", "--quiet"], 1, "fewer than one batch")
    expect_error("not a dataset", ["evaluate-generation", "--data", src, "--evaluator", ev], 2,
                 "neither a HumanML3D-format root")
    expect_error("train-evaluator twice", ["train-evaluator", "--config", cfg_path, "--data", hml, "--out", ev], 2,
                 "--resume")

if failures:
    sys.exit("FAIL:\n" + "\n".join(failures))
print("evaluate-generation: OK")
