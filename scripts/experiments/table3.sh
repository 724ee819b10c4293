#!/usr/bin/env bash
# Issue 4's experiment: the three rows of the paper's Table 3 (hybrid, latent-only, token-only) trained with
# the same budget (configs/experiments/table3-*.json: same sizes, steps, batch, data, seed) on the training
# takes of Bandai-Namco, evaluated on the held-out takes. docs/results.md has the figures and how they were run.
#   scripts/experiments/table3.sh [OUT]     (OUT defaults to runs/table3; needs the native build, see below)
# Environment: BIN (default build-native/examples/flowcomotion), FCM_DATA_DIR (default ../shared/data),
# PARALLEL=1 runs the three trainings at once (one thread each).
set -euo pipefail
here=$(cd "$(dirname "$0")/../.." && pwd)
out=${1:-$here/runs/table3}
bin=${BIN:-$here/build-native/examples/flowcomotion}
data=${FCM_DATA_DIR:-$here/../shared/data}/bandai
if [ ! -x "$bin" ]; then
  echo "table3.sh: $bin not found; build it with:" >&2
  echo "  cmake --preset native -DFCM_BUILD_EXAMPLES=ON && cmake --build build-native --target flowcomotion" >&2
  exit 2
fi
mkdir -p "$out"
train() {
  OMP_NUM_THREADS=1 "$bin" train --stage 1 --config "$here/configs/experiments/table3-$1.json" --data "$data" \
    --out "$out/$1" 2> "$out/$1.train.log"
}
if [ "${PARALLEL:-0}" = 1 ]; then
  for r in hybrid latent token; do train $r & done
  wait
else
  for r in hybrid latent token; do train $r; done
fi
for r in hybrid latent token; do
  "$bin" evaluate --model "$out/$r" --data "$data" --split test --json "$out/$r/metrics-test.json" > /dev/null
  "$bin" evaluate --model "$out/$r" --data "$data" --split train --json "$out/$r/metrics-train.json" > /dev/null
done
/usr/bin/python3 "$here/scripts/experiments/table3_report.py" "$out"
