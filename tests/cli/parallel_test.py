"""`mpirun -np N flowcomotion train`: data-parallel training on real Bandai clips (docs/distributed.md).

- equivalence: 2 and 3 ranks (3 oversubscribed on 2 cores), and 2 ranks x 2 micro-batches, write the checkpoint
  files of one process with as many micro-batches byte for byte, and the same losses, for stages 1, 2 and 3 over
  50 steps; against one process on the whole batch the losses and parameters agree to the measured tolerance;
- resume with another rank count: 1 process (2 micro-batches) to step 25, 2 ranks from there = 2 ranks throughout;
- a rank killed (SIGKILL) mid-run: the job ends with an error, the last checkpoint verifies (sha256sum -c), and a
  second launch resumes to the uninterrupted run's files;
- a data error on one rank (a motion file replaced mid-run): one error line naming the file, the last
  checkpoint intact, and the run resumes once the file is back;
- ranks started with different configs (MPMD) stop before training with one message, nothing written.
(Ranks whose parameters differ at a checkpoint: tests/train_parallel_test.cpp, ranks as threads.)
Run by ctest (examples/CMakeLists.txt) when the tool was built with MPI:
    /usr/bin/python3 tests/cli/parallel_test.py --binary build/examples/flowcomotion --data-dir ../shared/data
"""
import argparse
import csv
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time

import numpy as np

ap = argparse.ArgumentParser()
ap.add_argument("--binary", required=True)
ap.add_argument("--data-dir", required=True)
ap.add_argument("--mpirun", default=shutil.which("mpirun") or "mpirun")
ap.add_argument("--report", help="write the measured differences to this JSON file")
args = ap.parse_args()
data = os.environ.get("FCM_DATA_DIR") or args.data_dir
bandai = os.path.join(data, "bandai")
if not os.path.isdir(bandai):
    sys.exit(f"FAIL: Bandai data '{bandai}' not found: set FCM_DATA_DIR")
failures = []
report = {}
FILES = {1: ["model.safetensors", "optimizer.safetensors", "distill.safetensors"],
         2: ["model.safetensors", "optimizer.safetensors"],
         3: ["model.safetensors", "optimizer.safetensors", "vocabulary.json"]}
# Open MPI refuses root without these; --oversubscribe lets 3 ranks share 2 cores.
MPI_ENV = {"OMPI_ALLOW_RUN_AS_ROOT": "1", "OMPI_ALLOW_RUN_AS_ROOT_CONFIRM": "1", "OMPI_MCA_rmaps_base_oversubscribe": "1",
           "OMPI_MCA_btl_vader_single_copy_mechanism": "none"}


def command(ranks, cfg, out, stage, *extra, data_root=None):
    cmd = [args.binary, "train", "--stage", str(stage), "--config", cfg, "--data", data_root or bandai, "--out", out, *extra]
    return [args.mpirun, "-np", str(ranks), *cmd] if ranks else cmd


def run(ranks, cfg, out, stage, *extra, want=0, data_root=None):
    env = dict(os.environ, **MPI_ENV)
    cmd = command(ranks, cfg, out, stage, *extra, data_root=data_root)
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    if (p.returncode == 0) != (want == 0):
        failures.append(f"{' '.join(cmd)}: exit {p.returncode}, wanted {'0' if want == 0 else 'an error'}\n{p.stderr[-2500:]}")
    return p


def read(path):
    with open(path, "rb") as f:
        return f.read()


def tensors(path):
    """The F32 / F64 tensors of a safetensors file."""
    raw = read(path)
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8:8 + n])
    out = {}
    for name, t in header.items():
        if name == "__metadata__":
            continue
        a, b = t["data_offsets"]
        out[name] = np.frombuffer(raw[8 + n + a:8 + n + b], dtype={"F32": np.float32, "F64": np.float64}[t["dtype"]])
    return out


def losses(run_dir, stage):
    """Every logged column but the throughput, per step."""
    with open(os.path.join(run_dir, f"stage{stage}", "log.csv")) as f:
        rows = list(csv.DictReader(f))
    return [{k: v for k, v in r.items() if k != "frames_per_s"} for r in rows]


def same_files(a, b, stage, what):
    for f in FILES[stage]:
        pa, pb = os.path.join(a, f"stage{stage}", f), os.path.join(b, f"stage{stage}", f)
        if not (os.path.exists(pa) and os.path.exists(pb)):
            failures.append(f"{what}: stage {stage} {f} missing")
        elif read(pa) != read(pb):
            failures.append(f"{what}: stage {stage} {f} differs")
    if os.path.exists(os.path.join(a, f"stage{stage}", "log.csv")) and losses(a, stage) != losses(b, stage):
        failures.append(f"{what}: stage {stage} log.csv losses differ")


def copy_run(src, dst, stages):
    os.makedirs(dst)
    for f in os.listdir(src):
        p = os.path.join(src, f)
        if os.path.isdir(p):
            if f == "cache" or (f.startswith("stage") and int(f[5:]) in stages):
                shutil.copytree(p, os.path.join(dst, f))
        else:
            shutil.copy(p, dst)


def verify_checksums(stage_dir, what):
    p = subprocess.run(["sha256sum", "--quiet", "-c", "SHA256SUMS"], cwd=stage_dir, capture_output=True, text=True)
    if p.returncode != 0:
        failures.append(f"{what}: sha256sum -c in {stage_dir}: {p.stdout}{p.stderr}")


def rank_pids(out, rank):
    """The pids of our tool's processes with this MPI rank (their environment says so)."""
    pids = []
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            cmdline = read(f"/proc/{pid}/cmdline").split(b"\0")
            environ = read(f"/proc/{pid}/environ").split(b"\0")
        except OSError:
            continue
        if cmdline and os.path.basename(cmdline[0].decode(errors="replace")) == "flowcomotion" and out.encode() in b" ".join(cmdline) \
                and f"OMPI_COMM_WORLD_RANK={rank}".encode() in environ:
            pids.append(int(pid))
    return pids


def error_lines(text):
    return [l for l in text.splitlines() if l.startswith("flowcomotion: error:")]


with tempfile.TemporaryDirectory() as tmp:
    here = os.path.dirname(os.path.abspath(__file__))
    cfg = json.load(open(os.path.join(here, "..", "..", "configs", "tiny.json")))
    cfg["optim"].update({"steps": 50, "warmup_steps": 5})
    cfg["data"].update({"batch_size": 6, "max_clips": 9})  # 9 clips: batches of 6 and 3 (1 sample per shard of 3)
    cfg["log"] = {"every": 1, "checkpoint_every": 25}
    cfg["distill"].update({"warmup_steps": 5, "hold_steps": 100})
    cfg["flow"]["optim"].update({"steps": 50, "warmup_steps": 5})
    cfg["flow"].update({"batch_size": 6, "eval_every": 25})
    cfg_path = os.path.join(tmp, "cfg.json")
    json.dump(cfg, open(cfg_path, "w"))
    d = lambda name: os.path.join(tmp, name)

    # ---- stage 1: one process (whole batch, 2, 3 and 4 micro-batches) and 2 / 3 ranks
    run(None, cfg_path, d("whole"), 1)
    for m in (2, 3, 4):
        run(None, cfg_path, d(f"m{m}"), 1, "--micro-batches", str(m))
    run(2, cfg_path, d("np2"), 1)
    run(3, cfg_path, d("np3"), 1)
    run(2, cfg_path, d("np2m2"), 1, "--micro-batches", "2")
    p = run(2, cfg_path, d("np2-ar"), 1, "--reduction", "allreduce")
    same_files(d("m2"), d("np2"), 1, "2 ranks vs 1 process x 2 micro-batches")
    same_files(d("m3"), d("np3"), 1, "3 ranks vs 1 process x 3 micro-batches")
    same_files(d("m4"), d("np2m2"), 1, "2 ranks x 2 micro-batches vs 1 process x 4")
    if "data-parallel, MPI, 2 ranks" not in (p.stderr or ""):
        failures.append(f"mpirun -np 2: no data-parallel line on stderr:\n{p.stderr[-800:]}")

    def compare_whole(run_dir, stage, what):
        """Against one process on the whole batch: the largest loss and parameter differences."""
        la, lb = losses(d("whole") if stage == 1 else d("whole-s23"), stage), losses(run_dir, stage)
        col = "loss"
        worst_loss = max(abs(float(a[col]) - float(b[col])) / abs(float(a[col])) for a, b in zip(la, lb))
        ta = tensors(os.path.join(d("whole") if stage == 1 else d("whole-s23"), f"stage{stage}", "model.safetensors"))
        tb = tensors(os.path.join(run_dir, f"stage{stage}", "model.safetensors"))
        # Attention's key biases are left out: softmax ignores them, so their gradient is rounding noise that Adam
        # turns into full steps (tests/train_parallel_test.cpp, gradient_is_zero_in_exact_arithmetic).
        worst, where = max((float(np.max(np.abs(ta[k] - tb[k]))) / (float(np.max(np.abs(ta[k]))) + 1e-3), k)
                           for k in ta if not k.endswith("k_proj.bias"))
        report[f"{what} stage {stage}"] = {"largest_relative_loss_difference": worst_loss,
                                           "largest_parameter_difference_relative_to_its_tensor_max": worst,
                                           "in": where, "steps": len(la)}
        # Measured 2026-12-25 (docs/distributed.md): losses within 1e-5 relative, parameters within 1e-4 of
        # their tensor's largest value over 50 steps (float sums in another order, through Adam).
        if len(la) != len(lb) or worst_loss > 1e-3 or worst > 1e-2:
            failures.append(f"{what} stage {stage} vs the whole batch: losses differ by {worst_loss:.3g} (relative), "
                            f"parameters by {worst:.3g}")

    for name in ("np2", "np3"):
        if os.path.exists(os.path.join(d(name), "stage1", "model.safetensors")):
            compare_whole(d(name), 1, name)
    # Allreduce: another summation order, the same tolerance
    if os.path.exists(os.path.join(d("np2-ar"), "stage1", "model.safetensors")):
        compare_whole(d("np2-ar"), 1, "np2 allreduce")

    # ---- stages 2 and 3 on stage 1 of the whole-batch run
    if os.path.exists(os.path.join(d("whole"), "stage1", "model.safetensors")):
        for name in ("whole-s23", "m2-s23", "np2-s23"):
            copy_run(d("whole"), d(name), stages={1})
        for stage in (2, 3):
            run(None, cfg_path, d("whole-s23"), stage)
            run(None, cfg_path, d("m2-s23"), stage, "--micro-batches", "2")
            run(2, cfg_path, d("np2-s23"), stage)
            same_files(d("m2-s23"), d("np2-s23"), stage, "2 ranks vs 1 process x 2 micro-batches")
            compare_whole(d("np2-s23"), stage, "np2")

    # ---- resume with another rank count: 1 process x 2 micro-batches to step 25, then 2 ranks
    run(None, cfg_path, d("resume"), 1, "--micro-batches", "2", "--stop-at", "25")
    run(2, cfg_path, d("resume"), 1, "--resume")
    same_files(d("m2"), d("resume"), 1, "1 process to step 25, 2 ranks from there")
    # and back: 2 ranks to 25, one process x 2 micro-batches from there
    run(2, cfg_path, d("resume-back"), 1, "--stop-at", "25")
    run(None, cfg_path, d("resume-back"), 1, "--resume", "--micro-batches", "2")
    same_files(d("m2"), d("resume-back"), 1, "2 ranks to step 25, 1 process from there")

    # ---- a rank killed mid-run, then a second launch
    long_cfg = json.loads(json.dumps(cfg))
    long_cfg["optim"]["steps"] = 400
    long_cfg["log"] = {"every": 1, "checkpoint_every": 10}
    long_path = d("long.json")
    json.dump(long_cfg, open(long_path, "w"))
    run(None, long_path, d("long-ref"), 1, "--micro-batches", "2")
    killed = d("killed")
    proc = subprocess.Popen(command(2, long_path, killed, 1), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, **MPI_ENV))
    sums = os.path.join(killed, "stage1", "SHA256SUMS")
    deadline = time.time() + 120
    victims = []
    while time.time() < deadline and proc.poll() is None:
        if os.path.exists(sums):
            victims = rank_pids(killed, 1)
            if victims:
                break
        time.sleep(0.05)
    if not victims:
        failures.append("killed rank: never saw a checkpoint and rank 1 of the running job")
        proc.kill()
        proc.communicate()
    else:
        for pid in victims:
            os.kill(pid, signal.SIGKILL)
        try:
            _, err = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
            failures.append("killed rank: the job did not end within 120 s of rank 1's death")
        if proc.returncode == 0:
            failures.append("killed rank: mpirun exited 0")
        if "signal 9" not in err and "Killed" not in err:
            failures.append(f"killed rank: no word of the killed process on stderr:\n{err[-1500:]}")
        verify_checksums(os.path.join(killed, "stage1"), "killed rank")
        run(2, long_path, killed, 1, "--resume")
        same_files(d("long-ref"), killed, 1, "killed rank 1, resumed")

    # ---- ranks started differently (MPMD: one command per rank): a config that differs on one machine
    other = json.loads(json.dumps(cfg))
    other["seed"] = cfg["seed"] + 1
    other_path = d("other.json")
    json.dump(other, open(other_path, "w"))
    mpmd = [args.mpirun, "-np", "1", *command(None, cfg_path, d("mpmd"), 1), ":", "-np", "1",
            *command(None, other_path, d("mpmd"), 1)]
    p = subprocess.run(mpmd, capture_output=True, text=True, env=dict(os.environ, **MPI_ENV), timeout=300)
    lines = error_lines(p.stderr)
    if p.returncode == 0 or len(lines) != 1 or "rank 1 was started with another configuration" not in lines[0]:
        failures.append(f"ranks with different configs: exit {p.returncode}, expected one error line, got:\n{p.stderr[-1500:]}")
    if os.path.exists(os.path.join(d("mpmd"), "stage1", "model.safetensors")):
        failures.append("ranks with different configs: a checkpoint was written")

    # ---- a data error on one rank: a HumanML3D-format root read lazily, one motion file replaced mid-run by one
    # of another length (the dataset checks each file it reads against what it listed)
    h3d = d("h3d")
    p = subprocess.run([args.binary, "prepare-dataset", "--preset", "bandai", "--source", bandai, "--out", h3d,
                        "--max-clips", "12"], capture_output=True, text=True)
    if p.returncode != 0:
        failures.append(f"prepare-dataset: exit {p.returncode}\n{p.stderr[-1500:]}")
    else:
        hcfg = json.loads(json.dumps(cfg))
        hcfg["optim"]["steps"] = 600
        hcfg["data"].update({"batch_size": 64, "max_clips": 0})  # every entry in every batch
        hcfg["log"] = {"every": 1, "checkpoint_every": 20}
        hpath = d("h3d.json")
        json.dump(hcfg, open(hpath, "w"))
        train_ids = [l.strip() for l in open(os.path.join(h3d, "train.txt")) if l.strip()]
        victim = os.path.join(h3d, "new_joint_vecs", train_ids[-1] + ".npy")
        good = read(victim)
        run(None, hpath, d("h3d-ref"), 1, "--micro-batches", "2", data_root=h3d)
        hrun = d("h3d-run")
        proc = subprocess.Popen(command(2, hpath, hrun, 1, data_root=h3d), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, env=dict(os.environ, **MPI_ENV))
        sums = os.path.join(hrun, "stage1", "SHA256SUMS")
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None and not os.path.exists(sums):
            time.sleep(0.02)
        np.save(victim + ".tmp.npy", np.load(victim)[:-8])
        os.replace(victim + ".tmp.npy", victim)
        try:
            _, err = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
        lines = error_lines(err)
        report["data error message"] = lines
        if proc.returncode == 0 or len(lines) != 1 or os.path.basename(victim) not in lines[0] \
                or "changed since the dataset was loaded" not in lines[0]:
            failures.append(f"data error on one rank: exit {proc.returncode}, expected one error line naming "
                            f"{os.path.basename(victim)}, got:\n{err[-2000:]}")
        verify_checksums(os.path.join(hrun, "stage1"), "data error")
        with open(victim, "wb") as f:
            f.write(good)
        run(2, hpath, hrun, 1, "--resume", data_root=h3d)
        same_files(d("h3d-ref"), hrun, 1, "data error, file restored, resumed")

if args.report:
    with open(args.report, "w") as f:
        json.dump(report, f, indent=2)
for k, v in report.items():
    print(f"{k}: {v}")
if failures:
    print("\n".join("FAIL: " + f for f in failures))
    sys.exit(1)
print("parallel_test: all checks passed")
