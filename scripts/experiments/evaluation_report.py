"""The docs/results.md table of issue 12 from evaluate-generation's JSON files:
    /usr/bin/python3 scripts/experiments/evaluation_report.py docs/results/evaluation/bundled-euler40.json [...]
The Real row comes from the first file (every file has one, from the same seeds)."""
import json
import sys


def cell(m, digits=3):
    return "—" if m is None else f"{m['mean']:.{digits}f} ± {m['ci95']:.{digits}f}"


def row(name, r):
    return (f"| {name} | {cell(r['fid'])} | {cell(r['r_precision_top1'])} | {cell(r['r_precision_top2'])} | "
            f"{cell(r['r_precision_top3'])} | {cell(r['mm_dist'])} | {cell(r['diversity'])} | {cell(r['mmodality'])} | "
            f"{cell(r['foot_skating_ratio'])} | {cell(r['floor_penetration_m'], 4)} | {cell(r['jerk_m_per_s3'], 1)} |")


files = sys.argv[1:]
runs = [json.load(open(f)) for f in files]
print("| row | FID ↓ | R@1 ↑ | R@2 ↑ | R@3 ↑ | MM-Dist ↓ | Diversity → | MModality ↑ | foot skating ↓ | floor penetration (m) ↓ | jerk (m/s³) |")
print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
print(row("Real (test takes)", runs[0]["real"]))
for f, j in zip(files, runs):
    steps = j["steps"] or 40
    print(row(f"bundled model, {steps} Euler steps, CFG 2", j["generated"]))
print()
for f, j in zip(files, runs):
    s = j["samples"]
    print(f"- `{f}`: {s['replications']} replications of {s['per_replication']} motions, MModality "
          f"{s['mm_captions']} × {s['mm_repeats']}, {s['generated_motions']} generated motions, "
          f"{j['seconds_per_sample']:.3f} s per generated motion, {j['seconds_total'] / 60:.1f} min in all; "
          f"evaluator sha256 {j['evaluator']['sha256'][:12]}…")
