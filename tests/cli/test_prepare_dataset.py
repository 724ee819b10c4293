"""End-to-end test of `flowcomotion prepare-dataset` (generic preset) and of training on its output: a folder of a
few real Bandai BVH clips with a captions JSON file becomes a HumanML3D-format folder, which reads back with the
expected files, shapes and tagged captions; `flowcomotion train --stage 1` runs a few steps on it with
configs/tiny.json; and broken folders (a missing split file, a text line with too few fields, a feature file of
the wrong width) and a bad captions file each fail with one error line naming the file (and line). Run by ctest
(examples/CMakeLists.txt):
    /usr/bin/python3 tests/cli/test_prepare_dataset.py --binary build/examples/flowcomotion --data-dir ../shared/data
"""
import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile

import numpy as np

ap = argparse.ArgumentParser()
ap.add_argument("--binary", required=True)
ap.add_argument("--data-dir", required=True)
args = ap.parse_args()
data = os.path.abspath(os.environ.get("FCM_DATA_DIR") or args.data_dir)
clips_dir = os.path.join(data, "bandai", "dataset-1", "data")
if not os.path.isdir(clips_dir):
    sys.exit(f"FAIL: Bandai data '{clips_dir}' not found: set FCM_DATA_DIR")

failures = []
STEMS = ["dataset-1_bow_active_001", "dataset-1_bow_angry_001", "dataset-1_bow_childish_001",
         "dataset-1_bow_feminine_001", "dataset-1_bow_happy_001", "dataset-1_bow_normal_001"]


def run(*cmd, want=0):
    p = subprocess.run([args.binary, *cmd], capture_output=True, text=True)
    if p.returncode != want:
        failures.append(f"{' '.join(cmd)}: exit {p.returncode}, wanted {want}\n{p.stderr[-2000:]}")
    return p


def one_error_naming(p, *needles, what):
    lines = p.stderr.strip().splitlines()
    last = lines[-1] if lines else ""
    if not last.startswith("flowcomotion: error:") or any(n not in last for n in needles):
        failures.append(f"{what}: expected one error naming {needles}, got {p.stderr[-800:]!r}")


with tempfile.TemporaryDirectory() as tmp:
    src = os.path.join(tmp, "bvh")
    os.makedirs(src)
    for s in STEMS:
        os.symlink(os.path.join(clips_dir, s + ".bvh"), os.path.join(src, s + ".bvh"))
    captions = {
        STEMS[0]: ["a person bows", {"text": "someone bends forward at the waist", "start": 0.5, "end": 2.5}],
        STEMS[1]: {"captions": ["an angry person takes a bow"], "split": "train"},
        STEMS[2]: {"captions": ["a child bows playfully"], "split": "train"},
        STEMS[3]: {"captions": ["someone bows gracefully"], "split": "train"},
        STEMS[4]: {"captions": ["a happy person bows"], "split": "test"},
        STEMS[5]: {"captions": ["a person bows normally"], "split": "val"},
    }
    cj = os.path.join(tmp, "captions.json")
    json.dump(captions, open(cj, "w"), indent=1)
    out = os.path.join(tmp, "hml")
    p = run("prepare-dataset", "--preset", "generic", "--source", src, "--captions", cj, "--out", out)
    if "wrote 6 clips" not in p.stdout or "filtered 0" not in p.stdout:
        failures.append(f"prepare-dataset summary: {p.stdout!r}")
    for f in ["Mean.npy", "Std.npy", "train.txt", "val.txt", "test.txt", "all.txt"]:
        if not os.path.isfile(os.path.join(out, f)):
            failures.append(f"prepare-dataset did not write {f}")
    if os.path.isfile(os.path.join(out, "Std.npy")):
        sd = np.load(os.path.join(out, "Std.npy"))
        mean = np.load(os.path.join(out, "Mean.npy"))
        if sd.shape != (263,) or mean.shape != (263,) or sd.dtype != np.float32 or not (sd > 0).all():
            failures.append(f"Mean/Std: shapes {mean.shape} {sd.shape}, dtype {sd.dtype}")
    for s in STEMS:
        try:
            v = np.load(os.path.join(out, "new_joint_vecs", s + ".npy"))
            j = np.load(os.path.join(out, "new_joints", s + ".npy"))
            if v.ndim != 2 or v.shape[1] != 263 or v.dtype != np.float32 or j.shape != (v.shape[0], 22, 3):
                failures.append(f"{s}: features {v.shape} {v.dtype}, joints {j.shape}")
        except OSError as e:
            failures.append(f"{s}: {e}")
    try:
        lines = open(os.path.join(out, "texts", STEMS[0] + ".txt")).read().splitlines()
        if len(lines) != 2 or lines[0] != "a person bows#a/DET person/NOUN bow/VERB#0.0#0.0" or not lines[1].endswith("#0.5#2.5"):
            failures.append(f"texts/{STEMS[0]}.txt: {lines}")
        train_ids = open(os.path.join(out, "train.txt")).read().split()
        if set(train_ids) != {STEMS[1], STEMS[2], STEMS[3]} | ({STEMS[0]} if STEMS[0] in train_ids else set()):
            failures.append(f"train.txt: {train_ids}")
        if open(os.path.join(out, "test.txt")).read().split() != [STEMS[4]] and STEMS[4] not in open(os.path.join(out, "test.txt")).read():
            failures.append("test.txt does not list the test clip")
    except OSError as e:
        failures.append(f"texts / splits: {e}")
    # Same input, same bytes.
    out2 = os.path.join(tmp, "hml2")
    run("prepare-dataset", "--preset", "generic", "--source", src, "--captions", cj, "--out", out2)
    for root, _, files in os.walk(out):
        for f in files:
            a = os.path.join(root, f)
            b = os.path.join(out2, os.path.relpath(a, out))
            if not os.path.isfile(b) or open(a, "rb").read() != open(b, "rb").read():
                failures.append(f"prepare-dataset is not deterministic: {os.path.relpath(a, out)}")

    # A few stage-1 steps of the tiny model on the folder.
    here = os.path.dirname(os.path.abspath(__file__))
    cfg = json.load(open(os.path.join(here, "..", "..", "configs", "tiny.json")))
    cfg["optim"]["steps"] = 4
    cfg["optim"]["warmup_steps"] = 2
    cfg["log"]["every"] = 2
    cfg["loss"]["distill"] = 0.0
    cfg_path = os.path.join(tmp, "cfg.json")
    json.dump(cfg, open(cfg_path, "w"))
    run_dir = os.path.join(tmp, "run")
    p = run("train", "--stage", "1", "--config", cfg_path, "--data", out, "--out", run_dir)
    if "filtered" not in p.stderr:
        failures.append(f"train did not report the filtered count: {p.stderr[-600:]!r}")
    if not os.path.isfile(os.path.join(run_dir, "stage1", "model.safetensors")):
        failures.append("train on a HumanML3D folder wrote no stage 1 model")
    elif open(os.path.join(run_dir, "Std.npy"), "rb").read() != open(os.path.join(out, "Std.npy"), "rb").read():
        failures.append("train did not take the folder's Std.npy")

    # Broken folders: each names the file (and the line).
    def broken(name):
        d = os.path.join(tmp, name)
        shutil.copytree(out, d)
        return d

    d = broken("no_split")
    os.remove(os.path.join(d, "train.txt"))
    p = run("train", "--stage", "1", "--config", cfg_path, "--data", d, "--out", os.path.join(tmp, "r1"), want=1)
    one_error_naming(p, "train.txt", what="missing split file")

    d = broken("short_line")
    t = os.path.join(d, "texts", STEMS[1] + ".txt")
    open(t, "a").write("a person bows#a/DET person/NOUN bow/VERB\n")
    p = run("train", "--stage", "1", "--config", cfg_path, "--data", d, "--out", os.path.join(tmp, "r2"), want=1)
    one_error_naming(p, t, "line 2", "4 fields", what="text line with too few fields")

    d = broken("wide")
    f = os.path.join(d, "new_joint_vecs", STEMS[2] + ".npy")
    np.save(f, np.zeros((60, 200), np.float32))
    p = run("train", "--stage", "1", "--config", cfg_path, "--data", d, "--out", os.path.join(tmp, "r3"), want=1)
    one_error_naming(p, f, "train.txt' line", "263", what="feature file of the wrong width")

    bad = os.path.join(tmp, "bad.json")
    open(bad, "w").write('{\n  "' + STEMS[0] + '": [\n    {"text": "a bow", "start": "soon"}\n  ]\n}\n')
    p = run("prepare-dataset", "--preset", "generic", "--source", src, "--captions", bad, "--out", os.path.join(tmp, "x"), want=1)
    one_error_naming(p, "bad.json", STEMS[0], "'start'", what="bad caption field")
    open(bad, "w").write('{\n  "' + STEMS[0] + '": [\n    "a bow",\n  \n')
    p = run("prepare-dataset", "--preset", "generic", "--source", src, "--captions", bad, "--out", os.path.join(tmp, "x"), want=1)
    one_error_naming(p, "bad.json", "line", what="malformed JSON")
    p = run("prepare-dataset", "--preset", "generic", "--source", src, "--out", os.path.join(tmp, "x"), want=2)
    one_error_naming(p, "--captions", what="generic without --captions")

for f in failures:
    print("FAIL:", f)
print("prepare-dataset:", "OK" if not failures else f"{len(failures)} problem(s)")
sys.exit(1 if failures else 0)
