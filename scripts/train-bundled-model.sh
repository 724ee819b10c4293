#!/usr/bin/env bash
# Trains the bundled model (models/flowcomotion-small) from configs/flowcomotion-small.json with the project's
# own tool, stage 1 -> 2 -> 3 on the Bandai-Namco training takes, then copies what inference needs into the
# model directory (no optimiser state, no cache). Times of each stage go to RUN/times.txt.
#   scripts/train-bundled-model.sh [RUN]        (RUN defaults to runs/bundle)
# Environment: BIN (default build-native/examples/flowcomotion), FCM_DATA_DIR (default ../shared/data).
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
run=${1:-$here/runs/bundle}
bin=${BIN:-$here/build-native/examples/flowcomotion}
data=${FCM_DATA_DIR:-$here/../shared/data}/bandai
cfg=$here/configs/flowcomotion-small.json
dest=$here/models/flowcomotion-small
if [ ! -x "$bin" ]; then
  echo "train-bundled-model.sh: $bin not found; build it with:" >&2
  echo "  cmake --preset native -DFCM_BUILD_EXAMPLES=ON && cmake --build build-native --target flowcomotion" >&2
  exit 2
fi
mkdir -p "$run"
for stage in 1 2 3; do
  if [ -f "$run/stage$stage/model.safetensors" ]; then echo "stage $stage: already trained in $run"; continue; fi
  start=$(date +%s)
  OMP_NUM_THREADS=1 "$bin" train --stage $stage --config "$cfg" --data "$data" --out "$run"
  echo "stage $stage: $(( $(date +%s) - start )) s" | tee -a "$run/times.txt"
done
mkdir -p "$dest/stage2" "$dest/stage3"
cp "$run/config.json" "$run/Mean.npy" "$run/Std.npy" "$dest/"
cp "$run/stage2/model.safetensors" "$dest/stage2/"
cp "$run/stage3/model.safetensors" "$run/stage3/vocabulary.json" "$run/stage3/config.json" "$dest/stage3/"
# The checksums fcm::Model::load verifies (fcm/io/checksums.hpp), for the files the bundle keeps.
(cd "$dest" && sha256sum config.json Mean.npy Std.npy >SHA256SUMS)
(cd "$dest/stage2" && sha256sum model.safetensors >SHA256SUMS)
(cd "$dest/stage3" && sha256sum config.json model.safetensors vocabulary.json >SHA256SUMS)
echo "bundled model written to $dest"
