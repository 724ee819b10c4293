#!/usr/bin/env bash
# What bf16 sampling (--precision bf16, the AVX-512 BF16 kernel) costs in accuracy on the bundled model:
#   1. the protocol's generation metrics, fp32 and bf16 rows, same seeds (evaluate-generation, as solvers.sh:
#      Bandai-Namco test takes, the shipped evaluator, 5 replications, MModality 20 x 11);
#   2. joint differences, bf16 against fp32, on real prompts: the first caption of the first N test entries
#      (default 48), 4 seeds each, 6 s motions (scripts/experiments/bf16_joints.py).
# Writes OUT/{fp32,bf16}.{json,txt} and OUT/joints.json (default OUT: docs/results/bf16). A row whose JSON exists
# is skipped, so a stopped run resumes.
#   scripts/experiments/bf16.sh [OUT]
# Environment: MODEL (default models/flowcomotion-small), BIN (default build-native/examples/flowcomotion),
# FCM_DATA_DIR (default ../shared/data), HML (the prepared folder, default runs/bandai-hml, made if missing),
# REPLICATIONS (5), MM_CAPTIONS (20), MM_REPEATS (11), THREADS (2), PROMPTS (48).
set -euo pipefail
here=$(cd "$(dirname "$0")/../.." && pwd)
out=${1:-$here/docs/results/bf16}
bin=${BIN:-$here/build-native/examples/flowcomotion}
model=${MODEL:-$here/models/flowcomotion-small}
data=${FCM_DATA_DIR:-$here/../shared/data}/bandai
if [ ! -x "$bin" ]; then
  echo "bf16.sh: $bin not found; build it with:" >&2
  echo "  cmake --preset native && cmake --build build-native --target flowcomotion" >&2
  exit 2
fi
hml=${HML:-$here/runs/bandai-hml}
mkdir -p "$out"
[ -f "$hml/test.txt" ] || "$bin" prepare-dataset --preset bandai --source "$data" --out "$hml" 2> "$out/prepare.log"
for precision in fp32 bf16; do
  json="$out/$precision.json"
  [ -f "$json" ] && continue
  "$bin" evaluate-generation --model "$model" --evaluator "$here/models/t2m-evaluator-bandai" --data "$hml" \
    --split test --seed 0 --replications "${REPLICATIONS:-5}" --mm-captions "${MM_CAPTIONS:-20}" \
    --mm-repeats "${MM_REPEATS:-11}" --threads "${THREADS:-2}" --precision "$precision" \
    --json "$json" --quiet > "$out/$precision.txt"
done
[ -f "$out/joints.json" ] || /usr/bin/python3 "$here/scripts/experiments/bf16_joints.py" --binary "$bin" --model "$model" \
  --data "$hml" --prompts "${PROMPTS:-48}" --json "$out/joints.json"
