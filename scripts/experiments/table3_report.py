"""Markdown table of the Table 3 experiment from its run directory (scripts/experiments/table3.sh):
metrics-test.json / metrics-train.json written by `flowcomotion evaluate`, and stage1/log.csv for the
training throughput (median frames/s over the logged steps) and the final training losses."""
import csv
import json
import os
import statistics
import sys

out = sys.argv[1]
rows = []
for r in ("hybrid", "latent", "token"):
    d = os.path.join(out, r)
    test = json.load(open(os.path.join(d, "metrics-test.json")))
    train = json.load(open(os.path.join(d, "metrics-train.json")))
    log = list(csv.DictReader(open(os.path.join(d, "stage1", "log.csv"))))
    fps = statistics.median(float(x["frames_per_s"]) for x in log)
    tail = log[-10:]
    rec = statistics.mean(float(x["rec"]) for x in tail)
    rows.append((r, test, train, fps, rec, len(log) and log[-1]["step"]))

print("| representation | test MPJPE mm | test global MPJPE mm | test root err mm | train MPJPE mm "
      "| codebook usage | perplexity | train frames/s (median) | final train rec |")
print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
for r, test, train, fps, rec, _ in rows:
    usage = f"{test['codebook_usage']:.3f}" if test["codebook_size"] else "-"
    ppl = f"{test['perplexity']:.1f}" if test["codebook_size"] else "-"
    print(f"| {r} | {test['mpjpe_mm']:.1f} | {test['global_mpjpe_mm']:.1f} | {test['root_error_mm']:.1f} "
          f"| {train['mpjpe_mm']:.1f} | {usage} | {ppl} | {fps:.0f} | {rec:.4f} |")
print()
blocks = list(rows[0][1]["block_rmse_std"])
print("| representation | " + " | ".join(blocks) + " |")
print("|---|" + "---:|" * len(blocks))
for r, test, *_ in rows:
    print(f"| {r} | " + " | ".join(f"{test['block_rmse_std'][b]:.3f}" for b in blocks) + " |")
print()
print(f"held-out clips: {rows[0][1]['clips']} ({rows[0][1]['frames']} frames); train clips evaluated: "
      f"{rows[0][2]['clips']}")
