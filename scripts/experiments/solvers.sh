#!/usr/bin/env bash
# Issue 13's speed-quality curve of the ODE solvers: one model's generation metrics on the Bandai-Namco test
# takes at each (solver, steps) row, judged by the shipped evaluator. Raw JSON and the printed summary of each
# row go to OUT (default docs/results/solvers); docs/results.md has the table
# (scripts/experiments/solvers_report.py OUT prints it).
#   scripts/experiments/solvers.sh [OUT]
# Environment: MODEL (default models/flowcomotion-small), BIN (default build-native/examples/flowcomotion),
# FCM_DATA_DIR (default ../shared/data), HML (the prepared folder, default runs/bandai-hml, made if missing),
# ROWS (default below, "solver:steps" words), REPLICATIONS (default 5), MM_CAPTIONS (default 20),
# MM_REPEATS (default 11), THREADS (default 2). A row whose JSON exists is skipped, so a stopped run resumes.
set -euo pipefail
here=$(cd "$(dirname "$0")/../.." && pwd)
out=${1:-$here/docs/results/solvers}
bin=${BIN:-$here/build-native/examples/flowcomotion}
model=${MODEL:-$here/models/flowcomotion-small}
data=${FCM_DATA_DIR:-$here/../shared/data}/bandai
rows=${ROWS:-"euler:40 euler:20 euler:10 euler:5 heun:10 heun:5 heun:3 midpoint:10 midpoint:5 midpoint:3 rk4:5 rk4:3"}
if [ ! -x "$bin" ]; then
  echo "solvers.sh: $bin not found; build it with:" >&2
  echo "  cmake --preset native && cmake --build build-native --target flowcomotion" >&2
  exit 2
fi
hml=${HML:-$here/runs/bandai-hml}
mkdir -p "$out"
[ -f "$hml/test.txt" ] || "$bin" prepare-dataset --preset bandai --source "$data" --out "$hml" 2> "$out/prepare.log"
for row in $rows; do
  solver=${row%%:*} steps=${row##*:}
  json="$out/${solver}_$steps.json"
  [ -f "$json" ] && continue
  "$bin" evaluate-generation --model "$model" --evaluator "$here/models/t2m-evaluator-bandai" --data "$hml" \
    --split test --seed 0 --replications "${REPLICATIONS:-5}" --mm-captions "${MM_CAPTIONS:-20}" \
    --mm-repeats "${MM_REPEATS:-11}" --threads "${THREADS:-2}" --solver "$solver" --steps "$steps" \
    --json "$json" --quiet > "$out/${solver}_$steps.txt"
done
