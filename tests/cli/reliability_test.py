"""Faults that long training runs and deployed models meet, on the real tool and real Bandai clips:

- kill anywhere: `flowcomotion train` (stages 1 and 3) SIGKILLed at random moments and as soon as a checkpoint
  write is seen in progress, resumed each time; the final checkpoint files equal an uninterrupted run's byte
  for byte, the log has every step once with the same losses, and `sha256sum -c` accepts every SHA256SUMS;
- a full disk (RLIMIT_FSIZE) during a checkpoint: one clear error line, the previous checkpoint intact and
  valid, and a later resume that still ends bit-identical;
- a NaN: training stops with the step and the tensor named, keeping the last good checkpoint;
- verified model files: a changed byte in a model file is refused naming the file; weights that are finite but
  overflow during sampling make `generate` fail without writing a motion;
- a batch too large for the memory: refused at once with the estimate, nothing allocated or written.
Run by ctest (examples/CMakeLists.txt):
    /usr/bin/python3 tests/cli/reliability_test.py --binary build/examples/flowcomotion --data-dir ../shared/data
"""
import argparse
import csv
import json
import os
import random
import re
import resource
import shutil
import struct
import subprocess
import sys
import tempfile
import time

import numpy as np

ap = argparse.ArgumentParser()
ap.add_argument("--binary", required=True)
ap.add_argument("--data-dir", required=True)
ap.add_argument("--seed", type=int, default=int(os.environ.get("FCM_FAULT_SEED", "20261218")))
args = ap.parse_args()
data = os.environ.get("FCM_DATA_DIR") or args.data_dir
bandai = os.path.join(data, "bandai")
if not os.path.isdir(bandai):
    sys.exit(f"FAIL: Bandai data '{bandai}' not found: set FCM_DATA_DIR")
rng = random.Random(args.seed)
failures = []
CHECKPOINT_FILES = {1: ["model.safetensors", "optimizer.safetensors", "distill.safetensors"],
                    3: ["model.safetensors", "optimizer.safetensors", "vocabulary.json", "config.json"]}


def run(*cmd, want=0, limit_bytes=None):
    pre = (lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))) if limit_bytes else None
    p = subprocess.run([args.binary, *cmd], capture_output=True, text=True, preexec_fn=pre)
    if p.returncode != want:
        failures.append(f"{' '.join(cmd)}: exit {p.returncode}, wanted {want}\n{p.stderr[-2000:]}")
    return p


def train_cmd(cfg_path, out, stage, resume):
    return ["train", "--stage", str(stage), "--config", cfg_path, "--data", bandai, "--out", out] + (["--resume"] if resume else [])


def read(path):
    with open(path, "rb") as f:
        return f.read()


def log_rows(stage_dir):
    """The log without its timing column: what must be identical between runs."""
    rows = list(csv.reader(open(os.path.join(stage_dir, "log.csv"))))
    col = rows[0].index("frames_per_s")
    return [r[:col] + r[col + 1:] for r in rows]


def checkpoint_step(path):
    n = struct.unpack("<Q", read(path)[:8])[0]
    return int(json.loads(read(path)[8:8 + n])["__metadata__"]["step"])


def sha256sum_ok(what, directory):
    p = subprocess.run(["sha256sum", "--check", "--strict", "--quiet", "SHA256SUMS"], cwd=directory, capture_output=True, text=True)
    if p.returncode != 0:
        failures.append(f"{what}: sha256sum -c in {directory} failed: {p.stdout}{p.stderr}")


def leftovers(directory):
    return [n for n in os.listdir(directory) if n == "checkpoint.next" or ".tmp." in n]


def killed_until_done(what, cfg_path, out, stage, kills, seconds):
    """Runs the stage to the end, SIGKILLing it up to `kills` times: alternately at a random moment within the
    first 20% of an uninterrupted run's `seconds` and as soon as a checkpoint write is seen in progress. Each
    restart resumes when a checkpoint was committed. Returns (kills made, kills inside a checkpoint write)."""
    stage_dir = os.path.join(out, f"stage{stage}")
    made = in_write = 0
    for k in range(kills):
        committed = os.path.exists(os.path.join(stage_dir, "SHA256SUMS"))
        p = subprocess.Popen([args.binary, *train_cmd(cfg_path, out, stage, committed)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        writing = False
        if k % 2 == 0:
            try:
                p.wait(timeout=rng.uniform(0.02, 0.2 * seconds))
                break  # it finished first: nothing left to interrupt
            except subprocess.TimeoutExpired:
                writing = os.path.exists(os.path.join(stage_dir, "checkpoint.next"))
        else:
            while p.poll() is None and not writing:
                writing = os.path.exists(os.path.join(stage_dir, "checkpoint.next"))
            if not writing:
                break
        p.kill()
        p.wait()
        made += 1
        in_write += writing
    run(*train_cmd(cfg_path, out, stage, os.path.exists(os.path.join(stage_dir, "SHA256SUMS"))))
    if made < kills // 2:
        failures.append(f"{what}: only {made} of {kills} kills happened before the run ended; the test needs a longer run")
    return made, in_write


def compare_runs(what, ref, got, stage):
    rd, gd = os.path.join(ref, f"stage{stage}"), os.path.join(got, f"stage{stage}")
    for f in CHECKPOINT_FILES[stage]:
        if not os.path.exists(os.path.join(gd, f)) or read(os.path.join(rd, f)) != read(os.path.join(gd, f)):
            failures.append(f"{what}: stage{stage}/{f} differs from the uninterrupted run's")
    if log_rows(rd) != log_rows(gd):
        failures.append(f"{what}: stage{stage}/log.csv differs from the uninterrupted run's (a step missing, "
                        f"repeated or with other losses)")
    sha256sum_ok(what, gd)
    if leftovers(gd):
        failures.append(f"{what}: left {leftovers(gd)} in {gd}")


with tempfile.TemporaryDirectory() as tmp:
    here = os.path.dirname(os.path.abspath(__file__))
    cfg = json.load(open(os.path.join(here, "..", "..", "configs", "tiny.json")))
    cfg["optim"]["steps"] = 300
    cfg["log"]["checkpoint_every"] = 1
    cfg["log"]["every"] = 1
    cfg["data"]["max_clips"] = 4
    cfg["distill"]["warmup_steps"] = 2
    cfg["flow"] = {"block": "orbit", "d_model": 32, "depth": 2, "heads": 4, "mlp_ratio": 2, "max_len": 32,
                   "dropout": 0.1, "text": {"dim": 16, "layers": 1, "heads": 2, "max_tokens": 16},
                   "optim": {"lr": 0.001, "warmup_steps": 1, "steps": 300}, "batch_size": 4, "max_length": 48,
                   "eval_every": 0, "eval_batches": 1, "sample_steps": 4, "solver": "euler", "cfg_scale": 2.0}
    cfg_path = os.path.join(tmp, "cfg.json")
    json.dump(cfg, open(cfg_path, "w"))

    # The uninterrupted reference.
    ref = os.path.join(tmp, "ref")
    seconds = {}
    for stage in (1, 3):
        t0 = time.monotonic()
        run(*train_cmd(cfg_path, ref, stage, False))
        seconds[stage] = time.monotonic() - t0
    print(f"reference: stage 1 {seconds[1]:.1f} s, stage 3 {seconds[3]:.1f} s")
    if failures:
        for f in failures:
            print("FAIL:", f)
        sys.exit(1)
    sha256sum_ok("reference run directory", ref)

    # Kill anywhere, stage 1 then stage 3 (on a copy of the reference's stage 1, which stage 3 reads frozen).
    killed = os.path.join(tmp, "killed")
    k1, n1 = killed_until_done("stage 1 killed", cfg_path, killed, 1, 8, seconds[1])
    compare_runs(f"stage 1 killed {k1} times", ref, killed, 1)
    killed3 = os.path.join(tmp, "killed3")
    shutil.copytree(ref, killed3, ignore=shutil.ignore_patterns("stage3"))
    k3, n3 = killed_until_done("stage 3 killed", cfg_path, killed3, 3, 6, seconds[3])
    compare_runs(f"stage 3 killed {k3} times", ref, killed3, 3)
    print(f"kills: stage 1 {k1} ({n1} during a checkpoint write), stage 3 {k3} ({n3} during a checkpoint write)")
    if n1 + n3 < 2:
        failures.append(f"only {n1 + n3} kills landed inside a checkpoint write; the test did not test that window")

    # A full disk during a checkpoint: stop at step 10, then resume under a file-size limit below every
    # checkpoint file's size (the log fits).
    full = os.path.join(tmp, "full")
    run(*train_cmd(cfg_path, full, 1, False), "--stop-at", "10")
    sd = os.path.join(full, "stage1")
    limit = min(os.path.getsize(os.path.join(sd, f)) for f in CHECKPOINT_FILES[1]) - 1
    if os.path.getsize(os.path.join(sd, "log.csv")) * 3 >= limit:
        failures.append(f"full disk: the log ({os.path.getsize(os.path.join(sd, 'log.csv'))} bytes) would hit the {limit}-byte limit")
    p = run(*train_cmd(cfg_path, full, 1, True), want=1, limit_bytes=limit)
    lines = p.stderr.strip().splitlines()
    if not lines or not lines[-1].startswith("flowcomotion: error:") or "File too large" not in lines[-1] or \
            "keeps the previous one" not in lines[-1]:
        failures.append(f"full disk: expected one error line naming the file-size error, got {p.stderr[-600:]!r}")
    if checkpoint_step(os.path.join(sd, "model.safetensors")) != 10:
        failures.append("full disk: the step-10 checkpoint did not survive")
    sha256sum_ok("full disk", sd)
    if leftovers(sd):
        failures.append(f"full disk: left {leftovers(sd)} in {sd}")
    run(*train_cmd(cfg_path, full, 1, True))
    compare_runs("full disk, then resumed", ref, full, 1)

    # A NaN: a learning rate that makes the parameters overflow float after one update.
    nan_cfg = json.loads(json.dumps(cfg))
    nan_cfg["optim"].update({"lr": 1e30, "min_lr": 0.0, "warmup_steps": 0, "clip": 0.0, "steps": 10})
    nan_path = os.path.join(tmp, "nan.json")
    json.dump(nan_cfg, open(nan_path, "w"))
    nan_out = os.path.join(tmp, "nan")
    p = run(*train_cmd(nan_path, nan_out, 1, False), want=1)
    m = re.search(r"stage 1 step (\d+): the (loss|gradient of) '([^']+)' is (nan|inf|-inf)", p.stderr)
    if not m or "stopped before the update" not in p.stderr:
        failures.append(f"NaN: expected the step and the tensor named, got {p.stderr[-600:]!r}")
    else:
        step = int(m.group(1))
        sd = os.path.join(nan_out, "stage1")
        if step > 1 and checkpoint_step(os.path.join(sd, "model.safetensors")) != step - 1:
            failures.append(f"NaN at step {step}: the last good checkpoint (step {step - 1}) is not the one kept")
        if step > 1:
            sha256sum_ok("NaN", sd)
        print(f"NaN stop: {m.group(0)}")

    # Verified model files: one changed byte in stage 3's weights is refused, naming the file.
    model = os.path.join(tmp, "model")
    shutil.copytree(ref, model, ignore=shutil.ignore_patterns("cache"))
    head = os.path.join(model, "stage3", "model.safetensors")
    blob = bytearray(read(head))
    blob[-3] ^= 0x01
    open(head, "wb").write(bytes(blob))
    motion = os.path.join(tmp, "m.bvh")
    p = run("generate", "--model", model, "--text", "a person walks forward", "--out", motion, want=1)
    if "stage3/model.safetensors does not match its checksum" not in p.stderr or os.path.exists(motion):
        failures.append(f"changed byte: expected the checksum refusal naming the file, got {p.stderr[-600:]!r}")
    # Finite weights that overflow while sampling (every float tensor of the head times 1e18; SHA256SUMS made
    # again with coreutils, as a user who edits weights would): an error, and no motion written.
    blob = bytearray(read(os.path.join(ref, "stage3", "model.safetensors")))
    n = struct.unpack("<Q", blob[:8])[0]
    header = json.loads(blob[8:8 + n])
    for name, t in header.items():
        if name != "__metadata__" and t["dtype"] == "F32":
            b, e = t["data_offsets"]
            v = np.frombuffer(bytes(blob[8 + n + b:8 + n + e]), dtype="<f4") * np.float32(1e18)
            blob[8 + n + b:8 + n + e] = v.astype("<f4").tobytes()
    open(head, "wb").write(bytes(blob))
    subprocess.run("sha256sum config.json model.safetensors vocabulary.json > SHA256SUMS", shell=True,
                   cwd=os.path.join(model, "stage3"), check=True)
    p = run("generate", "--model", model, "--text", "a person walks forward", "--out", motion, want=1)
    if "non-finite" not in p.stderr or os.path.exists(motion):
        failures.append(f"overflowing weights: expected a non-finite error and no output, got {p.stderr[-600:]!r}")

    # A batch whose buffers cannot fit the process's memory limit (ulimit -d 1 GiB; the tiny model's 4096 x 128
    # frames need about 2 GiB): refused at once, before allocating, with the estimate and what is available.
    # An AddressSanitizer build cannot start under such a limit (its shadow-memory reservation counts against
    # RLIMIT_DATA) and the largest batch the CLI accepts fits this machine's memory, so there the case is skipped.
    with open(args.binary, "rb") as f:
        asan_tool = b"__asan_init" in f.read()
    if asan_tool:
        print("SKIP: huge batch (an ASan-instrumented tool cannot run under RLIMIT_DATA)")
    else:
        t0 = time.monotonic()
        batch_out = os.path.join(tmp, "batch.npy")
        gib = 1 << 30

        def data_limit():
            resource.setrlimit(resource.RLIMIT_DATA, (gib, gib))
        p = subprocess.run([args.binary, "generate", "--model", ref, "--text", "a person walks forward", "--frames",
                            "128", "--batch", "4096", "--quiet", "--out", batch_out], capture_output=True, text=True,
                           preexec_fn=data_limit)
        if p.returncode != 1:
            failures.append(f"huge batch: exit {p.returncode}, wanted 1: {p.stderr[-600:]}")
        took = time.monotonic() - t0
        lines = p.stderr.strip().splitlines()
        if len(lines) != 1 or "need about" not in lines[0] or "smaller batches" not in lines[0] or took > 10:
            failures.append(f"huge batch: expected one line with the estimate within seconds, got {p.stderr[-600:]!r} after {took:.1f} s")
        if any(n.startswith("batch") for n in os.listdir(tmp)):
            failures.append("huge batch: left an output behind")

for f in failures:
    print("FAIL:", f)
if failures:
    sys.exit(1)
print("OK: kill anywhere (stages 1 and 3), full disk, NaN stop, verified model files, " +
      ("memory limit skipped (ASan)" if asan_tool else "memory limit"))
