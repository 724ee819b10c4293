#!/usr/bin/env bash
# Issue 13's ablation harness: trains and evaluates the paper's variants (fcm::PaperVariants, listed by
# `flowcomotion variants`) with several seeds on the Bandai-Namco data, at one small size and budget for all
# (BASE, default configs/experiments/ablation-base.json). Per seed, each representation's stage 1 is trained
# once and shared by the variants that use it (the heads of Table 4 sit on the same representation, as in the
# paper); then each variant's stage 3 head, the reconstruction metrics of its representation on the test
# takes, and its generation metrics with the shipped evaluator. Every step is skipped when its output exists,
# so a stopped run continues where it was. Wall times go to OUT/times.tsv; raw JSON of every run to
# OUT/<variant>-s<seed>/{reconstruction,generation}.json; scripts/experiments/ablations_report.py OUT prints
# the tables of docs/results.md.
#   scripts/experiments/ablations.sh [OUT]          (OUT defaults to runs/ablations)
# Environment: VARIANTS (default: every variant), SEEDS (default "1 2 3"), BASE, BIN (default
# build-native/examples/flowcomotion), FCM_DATA_DIR (default ../shared/data), HML (the prepared folder,
# default runs/bandai-hml), REPLICATIONS (default 3), MM_CAPTIONS (default 0: no MModality), MM_REPEATS
# (default 10), THREADS (default 1 per job), JOBS (default 1: runs at once, each with THREADS threads),
# MAX_ENTRIES (default 0 = all: test entries per evaluation draw, for smoke runs).
set -euo pipefail
here=$(cd "$(dirname "$0")/../.." && pwd)
out=${1:-$here/runs/ablations}
bin=${BIN:-$here/build-native/examples/flowcomotion}
base=${BASE:-$here/configs/experiments/ablation-base.json}
data=${FCM_DATA_DIR:-$here/../shared/data}/bandai
hml=${HML:-$here/runs/bandai-hml}
seeds=${SEEDS:-"1 2 3"}
threads=${THREADS:-1}
if [ ! -x "$bin" ]; then
  echo "ablations.sh: $bin not found; build it with:" >&2
  echo "  cmake --preset native && cmake --build build-native --target flowcomotion" >&2
  exit 2
fi
variants=${VARIANTS:-$("$bin" variants)}
mkdir -p "$out"
[ -f "$hml/test.txt" ] || "$bin" prepare-dataset --preset bandai --source "$data" --out "$hml" 2> "$out/prepare.log"

# timed NAME CMD...: runs CMD with its log in OUT/NAME.log and appends "NAME<TAB>seconds" to OUT/times.tsv.
timed() {
  local name=$1; shift
  local start; start=$(date +%s)
  OMP_NUM_THREADS=$threads "$@" > "$out/$name.log" 2>&1
  printf '%s\t%s\n' "$name" "$(( $(date +%s) - start ))" >> "$out/times.tsv"
}

# The stage-1 representation of REPR and SEED, shared by the variants that use it.
representation() {
  local variant=$1 seed=$2 repr=${1%%-*}
  local dir=$out/repr-$repr-s$seed
  if [ ! -f "$dir/stage1/model.safetensors" ]; then
    "$bin" variants --config "$base" --variant "$variant" --seed "$seed" --out "$out/repr-$repr-s$seed.json" > /dev/null
    rm -rf "$dir"
    timed "repr-$repr-s$seed.stage1" "$bin" train --stage 1 --config "$out/repr-$repr-s$seed.json" --data "$data" --out "$dir"
  fi
  if [ ! -f "$dir/reconstruction.json" ]; then
    "$bin" evaluate --model "$dir" --data "$data" --split test --json "$dir/reconstruction.json" > /dev/null 2> "$dir/evaluate.log"
  fi
}

# One variant and seed: its head on the shared representation, then its generation metrics.
variant() {
  local variant=$1 seed=$2 repr=${1%%-*}
  local dir=$out/$variant-s$seed src=$out/repr-$repr-s$seed
  mkdir -p "$dir"
  if [ ! -f "$dir/stage3/model.safetensors" ] || [ ! -f "$dir/stage3.done" ]; then
    "$bin" variants --config "$base" --variant "$variant" --seed "$seed" --out "$dir/variant.json" > /dev/null
    for f in config.json Mean.npy Std.npy; do cp "$src/$f" "$dir/$f"; done
    rm -rf "$dir/stage1" && cp -r "$src/stage1" "$dir/stage1"
    resume=()
    [ -f "$dir/stage3/model.safetensors" ] && resume=(--resume)
    timed "$variant-s$seed.stage3" "$bin" train --stage 3 --config "$dir/variant.json" --data "$data" --out "$dir" "${resume[@]}"
    touch "$dir/stage3.done"
  fi
  cp "$src/reconstruction.json" "$dir/reconstruction.json"
  if [ ! -f "$dir/generation.json" ]; then
    timed "$variant-s$seed.evaluate" "$bin" evaluate-generation --model "$dir" --evaluator "$here/models/t2m-evaluator-bandai" \
      --data "$hml" --split test --seed 0 --replications "${REPLICATIONS:-3}" --mm-captions "${MM_CAPTIONS:-0}" \
      --mm-repeats "${MM_REPEATS:-10}" --threads "$threads" --max-entries "${MAX_ENTRIES:-0}" \
      --json "$dir/generation.json" --quiet
  fi
}

# run_all FUNCTION: FUNCTION VARIANT SEED for every pair, at most JOBS at once.
jobs_max=${JOBS:-1}
run_all() {
  local seen=" "
  for seed in $seeds; do
    for v in $variants; do
      # representation() once per (representation, seed): variants sharing one must not train it twice
      if [ "$1" = representation ]; then
        case "$seen" in *" ${v%%-*}-$seed "*) continue ;; esac
        seen="$seen${v%%-*}-$seed "
      fi
      while [ "$(jobs -rp | wc -l)" -ge "$jobs_max" ]; do wait -n; done
      "$1" "$v" "$seed" &
    done
  done
  for pid in $(jobs -p); do wait "$pid"; done   # a failed job stops the harness (set -e)
}
run_all representation   # every stage 1 first, so that no two heads wait on (or train) the same one
run_all variant
/usr/bin/python3 "$here/scripts/experiments/ablations_report.py" "$out"
