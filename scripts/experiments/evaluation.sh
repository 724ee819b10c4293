#!/usr/bin/env bash
# Issue 12's table: the generation metrics of the bundled model on the Bandai-Namco test takes, judged by the
# shipped evaluator (models/t2m-evaluator-bandai), at its default sampler (40 Euler steps, guidance 2) and at
# 10 Euler steps. Raw JSON goes to OUT (default docs/results/evaluation); docs/results.md has the table.
#   scripts/experiments/evaluation.sh [OUT]
# Environment: BIN (default build-native/examples/flowcomotion), FCM_DATA_DIR (default ../shared/data),
# HML (the prepared folder, default runs/bandai-hml, made if missing), REPLICATIONS (default 20), MM_CAPTIONS
# (default 100), MM_REPEATS (default 30), THREADS (default 2).
set -euo pipefail
here=$(cd "$(dirname "$0")/../.." && pwd)
out=${1:-$here/docs/results/evaluation}
bin=${BIN:-$here/build-native/examples/flowcomotion}
data=${FCM_DATA_DIR:-$here/../shared/data}/bandai
if [ ! -x "$bin" ]; then
  echo "evaluation.sh: $bin not found; build it with:" >&2
  echo "  cmake --preset native && cmake --build build-native --target flowcomotion" >&2
  exit 2
fi
hml=${HML:-$here/runs/bandai-hml}
mkdir -p "$out"
[ -f "$hml/test.txt" ] || "$bin" prepare-dataset --preset bandai --source "$data" --out "$hml" 2> "$out/prepare.log"
common=(--evaluator "$here/models/t2m-evaluator-bandai" --data "$hml" --split test --seed 0
        --replications "${REPLICATIONS:-20}" --mm-captions "${MM_CAPTIONS:-100}" --mm-repeats "${MM_REPEATS:-30}"
        --threads "${THREADS:-2}")
"$bin" evaluate-generation --model "$here/models/flowcomotion-small" "${common[@]}" \
  --json "$out/bundled-euler40.json" | tee "$out/bundled-euler40.txt"
"$bin" evaluate-generation --model "$here/models/flowcomotion-small" "${common[@]}" --steps 10 \
  --json "$out/bundled-euler10.json" | tee "$out/bundled-euler10.txt"
