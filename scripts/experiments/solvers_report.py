"""The docs/results.md speed-quality table of the ODE solvers from solvers.sh's JSON files:
    /usr/bin/python3 scripts/experiments/solvers_report.py docs/results/solvers
Seconds per motion come from DIR/timing.tsv (solver_timing.sh, measured apart on an otherwise idle machine)
when it exists; an evaluation's own clock is not used, since it runs beside whatever shares the machine.
A row "matches 40-step Euler" when its FID, R@1, R@3 and MM-Dist means each lie within the 40-step Euler row's 95%
interval or beyond it on the better side; the fewest network evaluations among those rows is the answer."""
import glob
import json
import os
import re
import sys

ORDER = {"euler": 0, "midpoint": 1, "heun": 2, "rk4": 3}
EVALS = {"euler": 1, "midpoint": 2, "heun": 2, "rk4": 4}
rows = []
for f in glob.glob(os.path.join(sys.argv[1], "*.json")):
    m = re.fullmatch(r"([a-z0-9]+)_(\d+)\.json", os.path.basename(f))
    if not m or m.group(1) not in ORDER:
        continue
    j = json.load(open(f))
    rows.append((m.group(1), int(m.group(2)), j))
rows.sort(key=lambda r: (ORDER[r[0]], -r[1]))
timing = {}
tsv = os.path.join(sys.argv[1], "timing.tsv")
if os.path.exists(tsv):
    for line in open(tsv).read().splitlines()[1:]:
        f = line.split("\t")
        timing[(f[0], int(f[1]))] = float(f[3])
ref = next((j for s, n, j in rows if s == "euler" and n == 40), None)


def cell(m, d=3):
    return f"{m['mean']:.{d}f} ± {m['ci95']:.{d}f}"


def matches(g):
    if ref is None:
        return False
    r = ref["generated"]
    fid_ok = g["fid"]["mean"] <= r["fid"]["mean"] + r["fid"]["ci95"]
    top1_ok = g["r_precision_top1"]["mean"] >= r["r_precision_top1"]["mean"] - r["r_precision_top1"]["ci95"]
    top3_ok = g["r_precision_top3"]["mean"] >= r["r_precision_top3"]["mean"] - r["r_precision_top3"]["ci95"]
    mm_ok = g["mm_dist"]["mean"] <= r["mm_dist"]["mean"] + r["mm_dist"]["ci95"]
    return fid_ok and top1_ok and top3_ok and mm_ok


print("| solver | steps | network evaluations | FID ↓ | R@1 ↑ | R@3 ↑ | MM-Dist ↓ | Diversity → | MModality ↑ | skating ↓ | s / motion | matches 40-step Euler |")
print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|")
best = None
for s, n, j in rows:
    g = j["generated"]
    nfe = n * EVALS[s]
    ok = matches(g)
    if ok and (best is None or nfe < best[2]):
        best = (s, n, nfe)
    mm = "—" if g.get("mmodality") is None else cell(g["mmodality"])
    print(f"| {s} | {n} | {nfe} | {cell(g['fid'])} | {cell(g['r_precision_top1'])} | {cell(g['r_precision_top3'])} | "
          f"{cell(g['mm_dist'])} | {cell(g['diversity'])} | {mm} | {cell(g['foot_skating_ratio'])} | "
          f"{'—' if (s, n) not in timing else format(timing[(s, n)], '.3f')} | {'yes' if ok else 'no'} |")
print()
if best:
    print(f"Fewest network evaluations within the 40-step Euler row's interval: {best[0]} × {best[1]} steps ({best[2]} evaluations).")
