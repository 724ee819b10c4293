"""The docs/results.md tables of issue 13's ablations from the harness's output directory:
    /usr/bin/python3 scripts/experiments/ablations_report.py runs/ablations [--json summary.json]
Per variant, each metric is the mean over seeds of the per-seed means (each one evaluate-generation's mean
over its replications) with a 95% Student-t interval over the seeds; the differences the issue asks about
(hybrid vs latent-only, flow matching vs diffusion, Orbit vs Nova) get a Welch 95% interval, so "beyond noise"
means the interval excludes 0."""
import argparse
import glob
import json
import math
import os
import re

from scipy import stats

ap = argparse.ArgumentParser()
ap.add_argument("out")
ap.add_argument("--json", help="also write the aggregated numbers here")
args = ap.parse_args()

runs = {}  # variant -> list of per-seed dicts
for d in sorted(glob.glob(os.path.join(args.out, "*-s[0-9]*"))):
    m = re.fullmatch(r"(.+)-s(\d+)", os.path.basename(d))
    if not m or m.group(1).startswith("repr-") or not os.path.isdir(d):
        continue
    g, r = os.path.join(d, "generation.json"), os.path.join(d, "reconstruction.json")
    if not (os.path.exists(g) and os.path.exists(r)):
        continue
    gen, rec = json.load(open(g)), json.load(open(r))
    row = {k: v["mean"] for k, v in gen["generated"].items() if v is not None}
    row.update(seed=int(m.group(2)), seconds_per_sample=gen["seconds_per_sample"], mpjpe_mm=rec["mpjpe_mm"],
               global_mpjpe_mm=rec["global_mpjpe_mm"])
    runs.setdefault(m.group(1), []).append(row)

times = {}
tsv = os.path.join(args.out, "times.tsv")
if os.path.exists(tsv):
    for line in open(tsv):
        name, sec = line.rstrip("\n").split("\t")
        times[name] = times.get(name, 0) + int(sec)


def summary(values):
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, float("nan"), n
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    return mean, stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n), n


def cell(variant, key, digits=3):
    if variant not in runs:
        return "—"
    mean, ci, n = summary([r[key] for r in runs[variant]])
    return f"{mean:.{digits}f}" + ("" if math.isnan(ci) else f" ± {ci:.{digits}f}")


def welch(a, b, key):
    """mean(a) - mean(b) and its Welch 95% interval."""
    xa, xb = [r[key] for r in runs.get(a, [])], [r[key] for r in runs.get(b, [])]
    if len(xa) < 2 or len(xb) < 2:
        return None
    ma, mb = sum(xa) / len(xa), sum(xb) / len(xb)
    va = sum((x - ma) ** 2 for x in xa) / (len(xa) - 1) / len(xa)
    vb = sum((x - mb) ** 2 for x in xb) / (len(xb) - 1) / len(xb)
    se = math.sqrt(va + vb)
    if se == 0:
        return ma - mb, 0.0
    df = (va + vb) ** 2 / (va ** 2 / (len(xa) - 1) + vb ** 2 / (len(xb) - 1))
    return ma - mb, stats.t.ppf(0.975, df) * se


def wall(variant):
    """Minutes of training (stage 1 of its representation, averaged over seeds, + its stage 3)."""
    seeds = [r["seed"] for r in runs.get(variant, [])]
    repr_name = variant.split("-")[0]
    s1 = [times.get(f"repr-{repr_name}-s{s}.stage1") for s in seeds]
    s3 = [times.get(f"{variant}-s{s}.stage3") for s in seeds]
    if not seeds or None in s1 or None in s3:
        return "—"
    return f"{sum(s1) / len(s1) / 60:.1f} + {sum(s3) / len(s3) / 60:.1f}"


METRICS = [("mpjpe_mm", "MPJPE mm ↓", 1), ("fid", "FID ↓", 3), ("r_precision_top1", "R@1 ↑", 3),
           ("r_precision_top3", "R@3 ↑", 3), ("mm_dist", "MM-Dist ↓", 3), ("diversity", "Diversity →", 3),
           ("foot_skating_ratio", "skating ↓", 3), ("seconds_per_sample", "s / sample", 3)]


def table(title, variants):
    print(f"**{title}**\n")
    print("| variant | seeds | " + " | ".join(h for _, h, _ in METRICS) + " | training min (stage 1 + 3) |")
    print("|---|---:|" + "---:|" * len(METRICS) + "---:|")
    for v in variants:
        n = len(runs.get(v, []))
        print(f"| {v} | {n} | " + " | ".join(cell(v, k, d) for k, _, d in METRICS) + f" | {wall(v)} |")
    print()


def difference(a, b):
    for key, label in (("fid", "FID"), ("r_precision_top3", "R@3"), ("mpjpe_mm", "MPJPE")):
        w = welch(a, b, key)
        if w is None:
            print(f"- {a} − {b}, {label}: fewer than 2 seeds on a side")
            continue
        d, ci = w
        verdict = "beyond noise" if abs(d) > ci else "within noise"
        print(f"- {a} − {b}, {label}: {d:+.3f} ± {ci:.3f} ({verdict})")
    print()


table("Table 3 analogue: the representation (Orbit, flow matching)",
      ["hybrid-orbit-flow_matching", "latent-orbit-flow_matching", "token-orbit-flow_matching",
       "concat-orbit-flow_matching"])
difference("hybrid-orbit-flow_matching", "latent-orbit-flow_matching")
difference("hybrid-orbit-flow_matching", "token-orbit-flow_matching")
difference("hybrid-orbit-flow_matching", "concat-orbit-flow_matching")
table("Table 4 analogue: representation × generation head (Orbit)",
      ["latent-orbit-flow_matching", "hybrid-orbit-flow_matching", "latent-orbit-diffusion", "hybrid-orbit-diffusion"])
difference("hybrid-orbit-flow_matching", "hybrid-orbit-diffusion")
difference("latent-orbit-flow_matching", "latent-orbit-diffusion")
table("Flow block at equal budget (hybrid, flow matching)", ["hybrid-orbit-flow_matching", "hybrid-nova-flow_matching"])
difference("hybrid-orbit-flow_matching", "hybrid-nova-flow_matching")
others = sorted(set(runs) - {v for v in runs if v.endswith(("flow_matching", "diffusion"))})
if others:
    table("Other variants", others)

if args.json:
    agg = {v: {k: dict(zip(("mean", "ci95", "seeds"), summary([r[k] for r in rs]))) for k, _, _ in METRICS}
           for v, rs in runs.items()}
    json.dump({"variants": agg, "runs": runs, "times_s": times}, open(args.json, "w"), indent=2)
