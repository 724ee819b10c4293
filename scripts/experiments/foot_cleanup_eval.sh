#!/usr/bin/env bash
# Issue 14's clean-up against the learned metrics: the bundled model's generations judged by the shipped
# evaluator (models/t2m-evaluator-bandai) on the Bandai-Namco test takes, three ways:
#   decoded   the decoder's features (what the evaluation table in docs/results.md measures), raw joints
#   raw       features made from the decoder's joints (--features-from-joints --raw-feet): the control
#   cleaned   features made from the cleaned joints (--features-from-joints): what a user gets
#   smoothed  the same with the clean-up's optional smoothing (--smooth 1.5)
# Raw JSON goes to OUT (default docs/results/control/evaluation); docs/control.md has the table.
#   scripts/experiments/foot_cleanup_eval.sh [OUT]
# ROWS (default "decoded raw cleaned smoothed") picks rows.
# Environment: BIN (default build/examples/flowcomotion), FCM_DATA_DIR (default ../shared/data), HML (the
# prepared folder, default runs/bandai-hml, made if missing), REPLICATIONS (default 5), STEPS (default 10),
# THREADS (default 2).
set -euo pipefail
here=$(cd "$(dirname "$0")/../.." && pwd)
out=${1:-$here/docs/results/control/evaluation}
bin=${BIN:-$here/build/examples/flowcomotion}
data=${FCM_DATA_DIR:-$here/../shared/data}/bandai
hml=${HML:-$here/runs/bandai-hml}
mkdir -p "$out"
[ -f "$hml/test.txt" ] || "$bin" prepare-dataset --preset bandai --source "$data" --out "$hml" 2> "$out/prepare.log"
common=(--model "$here/models/flowcomotion-small" --evaluator "$here/models/t2m-evaluator-bandai" --data "$hml"
        --split test --seed 0 --replications "${REPLICATIONS:-5}" --mm-captions 0 --steps "${STEPS:-10}"
        --threads "${THREADS:-2}" --quiet)
rows=" ${ROWS:-decoded raw cleaned smoothed} "
row() {  # NAME ARGS...: one evaluate-generation row, if NAME is in ROWS
  local name=$1; shift
  [[ $rows == *" $name "* ]] || return 0
  "$bin" evaluate-generation "${common[@]}" "$@" --json "$out/$name.json" | tee "$out/$name.txt"
}
row decoded --raw-feet
row raw --raw-feet --features-from-joints
row cleaned --features-from-joints
row smoothed --features-from-joints --smooth 1.5
