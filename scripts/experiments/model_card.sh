#!/usr/bin/env bash
# The figures of a model card that are not generation metrics (those come from solvers.sh / evaluation.sh):
# the held-out reconstruction of the Bandai-Namco test takes and the kinematic prompt checks, as raw JSON and
# the printed summaries, for one trained model. Used for the bundled model's before/after (issue 13).
#   scripts/experiments/model_card.sh MODEL OUT
# Environment: BIN (default build-native/examples/flowcomotion), FCM_DATA_DIR (default ../shared/data),
# SEEDS (samples per prompt, default 10), THREADS (default 2).
set -euo pipefail
here=$(cd "$(dirname "$0")/../.." && pwd)
if [ $# -ne 2 ]; then echo "usage: model_card.sh MODEL OUT" >&2; exit 2; fi
model=$1 out=$2
bin=${BIN:-$here/build-native/examples/flowcomotion}
data=${FCM_DATA_DIR:-$here/../shared/data}/bandai
if [ ! -x "$bin" ]; then
  echo "model_card.sh: $bin not found; build it with:" >&2
  echo "  cmake --preset native && cmake --build build-native --target flowcomotion" >&2
  exit 2
fi
mkdir -p "$out"
OMP_NUM_THREADS=${THREADS:-2} "$bin" evaluate --model "$model" --data "$data" --split test \
  --json "$out/reconstruction.json" > "$out/reconstruction.txt"
"$bin" check-prompts --model "$model" --seeds "${SEEDS:-10}" --threads "${THREADS:-2}" \
  --json "$out/prompts.json" > "$out/prompts.txt"
