#!/usr/bin/env bash
# Trains the shipped T2M evaluator (models/t2m-evaluator-bandai) from configs/evaluator-bandai.json with the
# project's own tool: the Bandai-Namco corpus prepared as a HumanML3D-format folder (prepare-dataset, 3
# generated captions per take, the split by take), then train-evaluator on its train split, then what
# evaluation needs copied into the model directory (no optimiser state). The time goes to RUN/times.txt.
#   scripts/train-evaluator.sh [RUN]        (RUN defaults to runs/evaluator-bandai)
# Environment: BIN (default build-native/examples/flowcomotion), FCM_DATA_DIR (default ../shared/data).
# An interrupted run continues where its last checkpoint left it (train-evaluator --resume).
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
run=${1:-$here/runs/evaluator-bandai}
bin=${BIN:-$here/build-native/examples/flowcomotion}
data=${FCM_DATA_DIR:-$here/../shared/data}/bandai
cfg=$here/configs/evaluator-bandai.json
dest=$here/models/t2m-evaluator-bandai
if [ ! -x "$bin" ]; then
  echo "train-evaluator.sh: $bin not found; build it with:" >&2
  echo "  cmake --preset native && cmake --build build-native --target flowcomotion" >&2
  exit 2
fi
mkdir -p "$run"
[ -f "$run/hml/train.txt" ] || "$bin" prepare-dataset --preset bandai --source "$data" --out "$run/hml" 2> "$run/prepare.log"
resume=()
[ -f "$run/evaluator/checkpoint/model.safetensors" ] && resume=(--resume)
start=$(date +%s)
"$bin" train-evaluator --config "$cfg" --data "$run/hml" --out "$run/evaluator" "${resume[@]}"
echo "train-evaluator: $(( $(date +%s) - start )) s" | tee -a "$run/times.txt"
mkdir -p "$dest"
for f in evaluator.json evaluator.safetensors vocabulary.txt mean.npy std.npy train_config.json log.csv; do
  cp "$run/evaluator/$f" "$dest/"
done
echo "evaluator written to $dest"
