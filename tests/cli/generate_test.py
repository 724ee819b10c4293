"""End-to-end test of `flowcomotion generate` and `flowcomotion check-prompts`: a tiny run directory trained
by the CLI itself (a few steps of stage 1 and stage 3 on real Bandai clips: untrained, but every file is the
real thing), then every output kind, batches, byte-identical repeats, and the error paths (one line, the
right exit status, no output left behind). Run by ctest:
    /usr/bin/python3 tests/cli/generate_test.py --binary build/examples/flowcomotion --data-dir ../shared/data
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


def read(path):
    with open(path, "rb") as f:
        return f.read()


def expect_error(what, cmd, code, must_contain, no_files=()):
    """A failing call: exit status `code`, exactly one 'flowcomotion: error:' line naming the problem, and
    none of `no_files` created."""
    p = run(*cmd, want=code)
    lines = p.stderr.strip().splitlines()
    if len(lines) != 1 or not lines[0].startswith("flowcomotion: error:"):
        failures.append(f"{what}: expected one error line, got {p.stderr!r}")
    elif must_contain not in lines[0]:
        failures.append(f"{what}: error line lacks {must_contain!r}: {lines[0]!r}")
    for f in no_files:
        if os.path.exists(f):
            failures.append(f"{what}: left {f} behind")
    return p


with tempfile.TemporaryDirectory() as tmp:
    here = os.path.dirname(os.path.abspath(__file__))
    cfg = json.load(open(os.path.join(here, "..", "..", "configs", "tiny.json")))
    cfg["optim"]["steps"] = 4
    cfg["optim"]["warmup_steps"] = 1
    cfg["log"]["checkpoint_every"] = 0
    cfg["data"]["max_clips"] = 4
    cfg["loss"]["distill"] = 0.0
    cfg["flow"] = {"block": "orbit", "d_model": 32, "depth": 2, "heads": 4, "mlp_ratio": 2, "max_len": 32,
                   "dropout": 0.1, "text": {"dim": 16, "layers": 1, "heads": 2, "max_tokens": 16},
                   "optim": {"lr": 0.001, "warmup_steps": 1, "steps": 4}, "batch_size": 4, "max_length": 48,
                   "eval_every": 0, "eval_batches": 1, "sample_steps": 8, "solver": "euler", "cfg_scale": 2.0}
    cfg_path = os.path.join(tmp, "cfg.json")
    json.dump(cfg, open(cfg_path, "w"))
    model = os.path.join(tmp, "run")
    run("train", "--stage", "1", "--config", cfg_path, "--data", bandai, "--out", model)
    run("train", "--stage", "3", "--config", cfg_path, "--data", bandai, "--out", model)
    if not os.path.exists(os.path.join(model, "stage3", "model.safetensors")):
        for f in failures:
            print("FAIL:", f)
        sys.exit("FAIL: could not train the tiny run directory")
    max_frames = 4 * min(cfg["model"]["max_latent_len"], cfg["flow"]["max_len"])
    text = "a person walks forward, then turns left"
    out = os.path.join(tmp, "out")
    os.makedirs(out)
    o = lambda name: os.path.join(out, name)  # noqa: E731
    gen = lambda *extra, want=0, text_override=None: run(  # noqa: E731
        "generate", "--model", model, "--text", text_override or text, *extra, want=want)

    # Every output kind at once; --quiet prints nothing.
    p = gen("--frames", "40", "--seed", "3", "--quiet", "--out", o("a.bvh"), "--out", o("a.npy"), "--out", o("a.html"))
    if p.stderr:
        failures.append(f"--quiet printed {p.stderr!r}")
    if sorted(os.listdir(out)) != ["a.bvh", "a.html", "a.npy"]:
        failures.append(f"outputs: {sorted(os.listdir(out))}")
    else:
        j = np.load(o("a.npy"))
        if j.shape != (40, 22, 3) or j.dtype != np.float32 or not np.isfinite(j).all():
            failures.append(f"joints .npy: shape {j.shape}, dtype {j.dtype}")
        bvh = open(o("a.bvh")).read()
        if not bvh.startswith("HIERARCHY") or "Frames: 40" not in bvh or "Frame Time: 0.05" not in bvh:
            failures.append(f"the .bvh is not a 40-frame 20 fps BVH: {bvh[:80]!r}")
        html = open(o("a.html")).read()
        if text not in html or "<html" not in html.lower():
            failures.append("the .html viewer lacks the caption")

    # Same inputs, same bytes; another seed, other values.
    gen("--frames", "40", "--seed", "3", "--quiet", "--out", o("b.bvh"), "--out", o("b.npy"), "--out", o("b.html"))
    for ext in ("bvh", "npy", "html"):
        if os.path.exists(o("b." + ext)) and read(o("a." + ext)) != read(o("b." + ext)):
            failures.append(f"repeat with the same seed: .{ext} differs")
    gen("--frames", "40", "--seed", "4", "--quiet", "--out", o("c.npy"))
    if os.path.exists(o("c.npy")) and np.array_equal(np.load(o("a.npy")), np.load(o("c.npy"))):
        failures.append("seed 4 gave the same motion as seed 3")

    # --features: the (T, 263) features; their recovery is the joints of the same run (without the foot
    # clean-up, which moves the joints: --raw-feet).
    gen("--frames", "40", "--seed", "3", "--quiet", "--raw-feet", "--out", o("raw.npy"))
    gen("--frames", "40", "--seed", "3", "--quiet", "--features", "--out", o("f.npy"))
    if os.path.exists(o("f.npy")):
        f = np.load(o("f.npy"))
        if f.shape != (40, 263) or not np.isfinite(f).all():
            failures.append(f"--features: shape {f.shape}")
        elif abs(float(f[0, 3]) - float(np.load(o("raw.npy"))[0, 0, 1])) > 1e-5:
            failures.append("--features: the root height differs from the --raw-feet joints' pelvis height")
        elif np.array_equal(np.load(o("raw.npy")), np.load(o("a.npy"))):
            failures.append("--raw-feet gave the same joints as the default (the foot clean-up did nothing)")

    # Timings on stderr without --quiet (and no progress bar: stderr is not a terminal here).
    p = gen("--seconds", "2.5", "--out", o("s.npy"))
    if not all(k in p.stderr for k in ("text encoding", "sampling", "decoding")) or "\r" in p.stderr:
        failures.append(f"timings: {p.stderr!r}")
    if os.path.exists(o("s.npy")) and np.load(o("s.npy")).shape[0] != 50:
        failures.append(f"--seconds 2.5 should give 50 frames, got {np.load(o('s.npy')).shape}")
    p = gen("--out", o("default.npy"), "--quiet")
    if os.path.exists(o("default.npy")) and np.load(o("default.npy")).shape[0] != min(120, max_frames):
        failures.append(f"default length: {np.load(o('default.npy')).shape}")

    # --batch: seeds K .. K+N-1, FILE_k; sample 0 is the seed-3 motion.
    gen("--frames", "40", "--seed", "3", "--batch", "3", "--quiet", "--out", o("batch.npy"), "--out", o("batch.bvh"))
    names = sorted(n for n in os.listdir(out) if n.startswith("batch"))
    want_names = sorted([f"batch_{k}.{e}" for k in range(3) for e in ("npy", "bvh")])
    if names != want_names:
        failures.append(f"--batch 3 wrote {names}, wanted {want_names}")
    else:
        b = [np.load(o(f"batch_{k}.npy")) for k in range(3)]
        if not np.allclose(b[0], np.load(o("a.npy")), atol=1e-4, rtol=1e-4):
            failures.append("--batch: sample 0 differs from the single seed-3 run")
        if not np.allclose(b[1], np.load(o("c.npy")), atol=1e-4, rtol=1e-4):
            failures.append("--batch: sample 1 differs from the single seed-4 run")
        if np.array_equal(b[0], b[2]):
            failures.append("--batch: samples 0 and 2 are equal")

    # Other solvers and settings run and change the result.
    gen("--frames", "40", "--seed", "3", "--solver", "rk4", "--steps", "3", "--cfg", "1.5", "--quiet",
        "--threads", "2", "--out", o("rk4.npy"))
    if os.path.exists(o("rk4.npy")) and np.array_equal(np.load(o("rk4.npy")), np.load(o("a.npy"))):
        failures.append("--solver rk4 gave the euler result")

    # Errors: one line, the exit status, no output; an existing output keeps its contents.
    before = read(o("a.npy"))
    x = o("x.npy")
    expect_error("empty text", ["generate", "--model", model, "--text", "", "--out", x], 2, "--text", [x])
    expect_error("no word", ["generate", "--model", model, "--text", "?!", "--out", x], 2, "--text", [x])
    expect_error("--frames 2", ["generate", "--model", model, "--text", text, "--frames", "2", "--out", x], 2,
                 f"4 to {max_frames} frames", [x])
    expect_error("--frames 100000", ["generate", "--model", model, "--text", text, "--frames", "100000",
                                     "--out", o("a.npy")], 2, "--frames 100000")
    if read(o("a.npy")) != before:
        failures.append("a failed run changed an existing output")
    expect_error("--seconds 0", ["generate", "--model", model, "--text", text, "--seconds", "0", "--out", x], 2,
                 "--seconds", [x])
    expect_error("missing model", ["generate", "--model", os.path.join(tmp, "nothing"), "--text", text, "--out", x],
                 2, "not a directory", [x])
    expect_error("unknown solver", ["generate", "--model", model, "--text", text, "--solver", "leapfrog", "--out", x],
                 2, "leapfrog", [x])
    expect_error("unknown extension", ["generate", "--model", model, "--text", text, "--out", o("x.txt")], 2,
                 "x.txt", [o("x.txt")])
    expect_error("--features without .npy", ["generate", "--model", model, "--text", text, "--features",
                                             "--out", o("x.bvh")], 2, "--features", [o("x.bvh")])
    expect_error("--seconds and --frames", ["generate", "--model", model, "--text", text, "--seconds", "2",
                                            "--frames", "40", "--out", x], 2, "excludes", [x])
    expect_error("missing --out", ["generate", "--model", model, "--text", text], 2, "--out")
    expect_error("a prompt without a known word", ["generate", "--model", model, "--text", "zorbles quixotically",
                                                   "--out", x], 2, "'zorbles', 'quixotically' are not in its vocabulary", [x])
    # A prompt with some unknown words: generated, and a warning on stderr names them (not with --quiet).
    p = gen("--frames", "40", "--seed", "3", "--out", o("unk.npy"), text_override=text + " zorbles")
    if "warning: the model does not know" not in p.stderr or "'zorbles'" not in p.stderr \
            or not os.path.exists(o("unk.npy")):
        failures.append(f"unknown word: no warning naming it or no output; stderr {p.stderr!r}")
    p = gen("--frames", "40", "--seed", "3", "--quiet", "--out", o("unk_quiet.npy"), text_override=text + " zorbles")
    if p.stderr:
        failures.append(f"--quiet with an unknown word printed {p.stderr!r}")
    expect_error("no such directory", ["generate", "--model", model, "--text", text,
                                       "--out", os.path.join(tmp, "no", "x.npy")], 1, "does not exist")
    expect_error("the same file twice", ["generate", "--model", model, "--text", text, "--out", x, "--out", x], 2,
                 "twice", [x])
    broken = os.path.join(tmp, "broken")
    shutil.copytree(model, broken)
    head = os.path.join(broken, "stage3", "model.safetensors")
    open(head, "wb").write(read(head)[:100])
    expect_error("corrupt model", ["generate", "--model", broken, "--text", text, "--out", x], 1,
                 "model.safetensors", [x])
    os.remove(head)
    expect_error("model without stage 3", ["generate", "--model", broken, "--text", text, "--out", x], 1,
                 "stage3/model.safetensors", [x])
    left = [n for n in os.listdir(out) if ".gen-" in n or ".tmp." in n]
    if left:
        failures.append(f"temporary files left behind: {left}")

    # check-prompts: accuracy per attribute on stdout, every outcome in --json.
    rj = os.path.join(tmp, "prompts.json")
    p = run("check-prompts", "--model", model, "--seeds", "1", "--steps", "2", "--json", rj)
    for a in ("turn", "hand", "direction", "all"):
        if a not in p.stdout:
            failures.append(f"check-prompts: no line for {a}: {p.stdout!r}")
    try:
        r = json.load(open(rj))
        if set(r["attributes"]) != {"turn", "hand", "direction"} or len(r["outcomes"]) != 14:
            failures.append(f"check-prompts json: {sorted(r['attributes'])}, {len(r['outcomes'])} outcomes")
        if sum(a["total"] for a in r["attributes"].values()) != 14 or not 0 <= r["accuracy"] <= 1:
            failures.append(f"check-prompts json totals: {r['attributes']}")
    except (OSError, ValueError, KeyError) as e:
        failures.append(f"check-prompts --json: {e}")
    expect_error("check-prompts missing model", ["check-prompts", "--model", os.path.join(tmp, "nothing")], 2,
                 "not a directory")
    expect_error("check-prompts bad json name", ["check-prompts", "--model", model, "--json", o("p.txt")], 2,
                 "p.txt", [o("p.txt")])
    if run("generate", "--help").returncode != 0:
        failures.append("generate --help failed")

for f in failures:
    print("FAIL:", f)
print("generate:", "OK" if not failures else f"{len(failures)} problem(s)")
sys.exit(1 if failures else 0)
