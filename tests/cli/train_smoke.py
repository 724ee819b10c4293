"""End-to-end smoke test of `flowcomotion train`, `reconstruct` and `evaluate` on real Bandai clips: a few
stage-1 (with distillation) and stage-2 steps of a tiny model, resume, a reconstruction whose shape and values
are checked, the evaluation metrics of held-out clips; plus the error paths a user hits first. Run by ctest (examples/CMakeLists.txt):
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
    cfg["distill"]["warmup_steps"] = 2
    cfg_path = os.path.join(tmp, "cfg.json")
    json.dump(cfg, open(cfg_path, "w"))
    out = os.path.join(tmp, "run")

    run("train", "--stage", "1", "--config", cfg_path, "--data", bandai, "--out", out)
    log = os.path.join(out, "stage1", "log.csv")
    rows = list(csv.reader(open(log))) if os.path.exists(log) else []
    if len(rows) < 2:
        failures.append(f"stage 1 wrote no log rows to {log}")
    else:
        col = rows[0].index("dis") if "dis" in rows[0] else None
        if col is None or not any(float(r[col]) > 0 for r in rows[1:]):
            failures.append(f"stage 1 logged no distillation loss: {rows[:3]}")
    if not os.path.exists(os.path.join(out, "stage1", "distill.safetensors")):
        failures.append("stage 1 with distillation wrote no distill.safetensors")
    # --resume continues from the checkpoint to a later step count.
    cfg_more = dict(cfg, optim=dict(cfg["optim"], steps=14))
    more_path = os.path.join(tmp, "cfg_more.json")
    json.dump(cfg_more, open(more_path, "w"))
    # A second run without --resume must refuse to overwrite; with --resume it continues.
    p = run("train", "--stage", "1", "--config", cfg_path, "--data", bandai, "--out", out, want=2)
    if len(p.stderr.strip().splitlines()) != 1 or not p.stderr.startswith("flowcomotion: error:"):
        failures.append(f"refusing to overwrite should print one error line, got: {p.stderr!r}")
    run("train", "--stage", "1", "--config", more_path, "--data", bandai, "--out", out, "--resume")
    rows = list(csv.reader(open(log))) if os.path.exists(log) else []
    if not rows or rows[-1][0] != "14":
        failures.append(f"--resume did not continue to step 14: last row {rows[-1] if rows else None}")
    run("train", "--stage", "2", "--config", cfg_path, "--data", bandai, "--out", out)
    # Stage 3: the flow head on the frozen stage-2 model, with the held-out flow loss in its log.
    cfg3 = dict(cfg, flow=dict(cfg["flow"], optim=dict(cfg["flow"]["optim"], steps=20), eval_every=10))
    cfg3_path = os.path.join(tmp, "cfg3.json")
    json.dump(cfg3, open(cfg3_path, "w"))
    run("train", "--stage", "3", "--config", cfg3_path, "--data", bandai, "--out", out)
    log3 = os.path.join(out, "stage3", "log.csv")
    rows3 = list(csv.DictReader(open(log3))) if os.path.exists(log3) else []
    held = [float(r["heldout_loss"]) for r in rows3 if r.get("heldout_loss")]
    if len(held) != 2 or not all(np.isfinite(held)):
        failures.append(f"stage 3 should log the held-out loss at steps 10 and 20, got {held}")
    p = run("train", "--stage", "3", "--config", cfg3_path, "--data", bandai, "--out", out, want=2)
    if "already holds a checkpoint" not in p.stderr:
        failures.append(f"stage 3 rerun without --resume: {p.stderr!r}")
    bad3 = dict(cfg3, flow=dict(cfg3["flow"], depth=3))
    bad3_path = os.path.join(tmp, "bad3.json")
    json.dump(bad3, open(bad3_path, "w"))
    p = run("train", "--stage", "3", "--config", bad3_path, "--data", bandai, "--out", out, "--resume", want=2)
    if "flow head differs" not in p.stderr:
        failures.append(f"stage 3 resume with another head: {p.stderr!r}")
    for f in ("stage1/model.safetensors", "stage1/optimizer.safetensors", "stage2/model.safetensors",
              "stage3/model.safetensors", "stage3/optimizer.safetensors", "stage3/vocabulary.json",
              "stage3/config.json"):
        if not os.path.exists(os.path.join(out, f)):
            failures.append(f"missing {f}")

    # Table 4's diffusion head on the same frozen representation: trained by the same command with
    # flow.objective "diffusion", recorded in its checkpoint, sampled by generate with the run's sampler.
    import shutil
    dout = os.path.join(tmp, "run-diffusion")
    shutil.copytree(out, dout, ignore=shutil.ignore_patterns("stage3"))
    cfgd = dict(cfg3, flow=dict(cfg3["flow"], objective="diffusion", sample_steps=8,
                                diffusion={"train_steps": 100, "prediction": "v", "sampler": "ddim"}))
    cfgd_path = os.path.join(tmp, "cfgd.json")
    json.dump(cfgd, open(cfgd_path, "w"))
    run("train", "--stage", "3", "--config", cfgd_path, "--data", bandai, "--out", dout)
    rec3 = json.load(open(os.path.join(dout, "stage3", "config.json"))) if os.path.exists(os.path.join(dout, "stage3", "config.json")) else {}
    if rec3.get("flow", {}).get("objective") != "diffusion" or rec3["flow"]["diffusion"].get("prediction") != "v":
        failures.append(f"stage 3 diffusion config not recorded: {rec3.get('flow')}")
    gd = os.path.join(tmp, "gd.npy")
    p = run("generate", "--model", dout, "--text", "a person walks forward", "--frames", "40", "--out", gd)
    if not os.path.exists(gd) or "diffusion" not in p.stderr + p.stdout:
        failures.append(f"generate with the diffusion head: {p.stderr[-500:]!r}")
    p = run("generate", "--model", dout, "--text", "a person walks", "--solver", "heun", "--out", gd + "2.npy", want=2)
    if "diffusion" not in p.stderr or os.path.exists(gd + "2.npy"):
        failures.append(f"an ODE solver for a diffusion head should be refused: {p.stderr!r}")
    # The ablation list: every variant's name, and one's config written from a base config.
    p = run("variants", "--json")
    listed = json.loads(p.stdout) if p.returncode == 0 else []
    names = [v["name"] for v in listed]
    for want in ("hybrid-orbit-flow_matching", "latent-orbit-flow_matching", "token-orbit-flow_matching",
                 "concat-orbit-flow_matching", "hybrid-nova-flow_matching", "hybrid-orbit-diffusion",
                 "latent-orbit-diffusion"):
        if want not in names:
            failures.append(f"variants: {want} missing from {names}")
    vcfg = os.path.join(tmp, "variant.json")
    run("variants", "--config", cfg3_path, "--variant", "latent-orbit-diffusion", "--seed", "9", "--out", vcfg)
    v = json.load(open(vcfg)) if os.path.exists(vcfg) else {}
    base_model = json.load(open(cfg3_path))["model"]
    if (v.get("representation"), v.get("seed"), v.get("flow", {}).get("objective"), v.get("flow", {}).get("block")) != \
            ("latent", 9, "diffusion", "orbit") or any(v["model"][k] != x for k, x in base_model.items()):
        failures.append(f"variants --config: {v.get('representation')}, {v.get('seed')}, {v.get('flow', {}).get('objective')}")
    p = run("variants", "--config", cfg3_path, "--variant", "hybrid-comet", "--out", vcfg + "2.json", want=2)
    if "hybrid-orbit-flow_matching" not in p.stderr or os.path.exists(vcfg + "2.json"):
        failures.append(f"variants with an unknown name: {p.stderr!r}")
    # A representation name this program was not built with is refused before anything is written.
    badr = dict(cfg, representation="comet")
    badr_path = os.path.join(tmp, "badr.json")
    json.dump(badr, open(badr_path, "w"))
    p = run("train", "--stage", "1", "--config", badr_path, "--data", bandai, "--out", os.path.join(tmp, "r3"), want=2)
    if "'comet'" not in p.stderr or "hybrid, latent, token or concat" not in p.stderr or os.path.exists(os.path.join(tmp, "r3")):
        failures.append(f"unknown representation: {p.stderr!r}")

    clip = os.path.join(bandai, "dataset-2", "data", "dataset-2_walk-turn-left_normal_001.bvh")
    rec = os.path.join(tmp, "rec.npy")
    run("reconstruct", "--model", out, "--skeleton", "bandai", clip, rec)
    if os.path.exists(rec):
        j = np.load(rec)
        if j.ndim != 3 or j.shape[1:] != (22, 3) or j.shape[0] < 60 or not np.isfinite(j).all():
            failures.append(f"reconstruction has shape {j.shape} or non-finite values")
    else:
        failures.append("reconstruct wrote nothing")

    # evaluate: held-out clips, every metric present and plausible; --json written atomically.
    mj = os.path.join(tmp, "metrics.json")
    p = run("evaluate", "--model", out, "--data", bandai, "--max-clips", "3", "--json", mj)
    try:
        m = json.load(open(mj))
        printed = json.loads(p.stdout)
        if m != printed:
            failures.append("evaluate: --json differs from what was printed")
        for k in ("mpjpe_mm", "global_mpjpe_mm", "root_error_mm", "perplexity", "reconstruct_frames_per_s"):
            if not (isinstance(m[k], float) and np.isfinite(m[k]) and m[k] > 0):
                failures.append(f"evaluate: {k} = {m[k]!r}")
        if m["clips"] != 3 or m["split"] != "test" or not 0 < m["codebook_usage"] <= 1:
            failures.append(f"evaluate: clips {m['clips']}, split {m['split']}, usage {m['codebook_usage']}")
        if set(m["block_rmse_std"]) != {"root_yaw_velocity", "root_velocity_xz", "root_height", "ric_positions",
                                        "rot_6d", "local_velocity", "foot_contacts"}:
            failures.append(f"evaluate: blocks {sorted(m['block_rmse_std'])}")
    except (OSError, ValueError, KeyError) as e:
        failures.append(f"evaluate: no usable metrics ({e}); stderr {p.stderr[-500:]!r}")
    p = run("evaluate", "--model", out, "--data", bandai, "--json", os.path.join(tmp, "m.txt"), want=2)
    if os.path.exists(os.path.join(tmp, "m.txt")) or len(p.stderr.strip().splitlines()) != 1:
        failures.append(f"evaluate with a .txt output: {p.stderr!r}")
    run("evaluate", "--model", os.path.join(tmp, "nothing"), "--data", bandai, want=2)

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
