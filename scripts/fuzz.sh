#!/usr/bin/env bash
# Fuzzes every parser of tests/fuzz with libFuzzer (clang, ASan + UBSan), each for SECONDS (default 600), one
# after another on one core, and writes a JSON summary (executions, coverage, corpus, findings per target).
#
#   scripts/fuzz.sh [SECONDS] [TARGET...]          e.g. scripts/fuzz.sh 600 bvh npy
#
# Seeds: the kept corpus of tests/fuzz/corpus/<target> (replayed by ctest) plus real files read at run time,
# never copied into the project: Bandai-Namco and CMU BVH files of FCM_DATA_DIR (shortened to a few frames so
# that libFuzzer mutates the structure, and a few whole), the HumanML3D statistics, the committed configs and
# the bundled model's vocabulary, and a prepared HumanML3D-format dataset (HML_DIR, when given).
# Output: build-fuzz/corpus/<target> (the grown corpus), build-fuzz/artifacts/<target>/ (crash/timeout/oom
# reproducers: minimise one with `build-fuzz/tests/fuzz/fcm_fuzz_<t> -minimize_crash=1 FILE`, then keep it in
# tests/fuzz/corpus/<t>/), build-fuzz/logs/<target>.log, and SUMMARY (default build-fuzz/summary.json).
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-600}
shift || true
targets=("$@")
[ ${#targets[@]} -eq 0 ] && targets=(bvh npy safetensors train_config humanml3d_text vocabulary captions_json)
data=${FCM_DATA_DIR:-../shared/data}
summary=${SUMMARY:-build-fuzz/summary.json}
bash scripts/setup.sh clang  # libFuzzer ships with Debian's clang

cmake --preset fuzz >/dev/null
cmake --build build-fuzz -j "${JOBS:-2}" >/dev/null

seed() {  # seed TARGET FILE...: copies real files into the run's corpus (never into the project)
  local t=$1; shift
  mkdir -p "build-fuzz/corpus/$t"
  for f in "$@"; do [ -f "$f" ] && cp "$f" "build-fuzz/corpus/$t/seed-$(basename "$(dirname "$f")")-$(basename "$f")"; done
  return 0
}
short_bvh() {  # short_bvh FILE OUT: the hierarchy and the first 3 frames, with a matching frame count
  awk 'BEGIN{m=0} /^Frames:/{print "Frames: 3"; next} /^Frame Time:/{print; m=1; n=0; next}
       m==1{ if (n<3) print; n++; next} {print}' "$1" >"$2"
}
for t in "${targets[@]}"; do mkdir -p "build-fuzz/corpus/$t" "build-fuzz/artifacts/$t" build-fuzz/logs; done
if [[ " ${targets[*]} " == *" bvh "* ]]; then
  n=0
  for f in $(ls "$data"/bandai/*/data/*.bvh "$data"/cmu/bvh/*.bvh 2>/dev/null | awk 'NR%97==1'); do
    short_bvh "$f" "build-fuzz/corpus/bvh/short-$n.bvh"; n=$((n + 1))
  done
  seed bvh "$(ls "$data"/cmu/bvh/*.bvh 2>/dev/null | head -1)"
fi
seed npy "$data"/humanml3d/*.npy models/flowcomotion-small/*.npy models/t2m-evaluator-bandai/*.npy
seed safetensors tests/parity/fixtures/io_ref/ref.safetensors tests/parity/fixtures/t2m_evaluator_small_model/evaluator.safetensors
seed train_config configs/*.json configs/experiments/*.json models/flowcomotion-small/config.json models/flowcomotion-small/stage3/config.json
seed vocabulary models/flowcomotion-small/stage3/vocabulary.json
if [ -n "${HML_DIR:-}" ]; then
  seed humanml3d_text $(ls "$HML_DIR"/texts/*.txt | head -20) "$HML_DIR"/val.txt
fi
seed captions_json "$data"/cmu/cmu_clips_with_text.json

echo "[" >"$summary.tmp"
first=1
for t in "${targets[@]}"; do
  bin=build-fuzz/tests/fuzz/fcm_fuzz_$t
  log=build-fuzz/logs/$t.log
  echo "fuzz: $t for $seconds s" >&2
  start=$(date +%s)
  set +e
  "$bin" "build-fuzz/corpus/$t" "tests/fuzz/corpus/$t" -max_total_time="$seconds" -max_len=16384 -timeout=10 \
    -rss_limit_mb=2048 -print_final_stats=1 -artifact_prefix="build-fuzz/artifacts/$t/" >"$log" 2>&1
  rc=$?
  set -e
  elapsed=$(( $(date +%s) - start ))
  execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' || true)
  last=$(grep -E '^#[0-9]+' "$log" | tail -1)
  cov=$(echo "$last" | grep -o 'cov: [0-9]*' | grep -o '[0-9]*' || true)
  ft=$(echo "$last" | grep -o 'ft: [0-9]*' | grep -o '[0-9]*' || true)
  corp=$(echo "$last" | grep -o 'corp: [0-9]*' | grep -o '[0-9]*' || true)
  findings=$(ls "build-fuzz/artifacts/$t" | wc -l)
  [ $first -eq 1 ] || echo "," >>"$summary.tmp"
  first=0
  printf '  {"target": "%s", "seconds": %s, "exit_code": %s, "executions": %s, "coverage_edges": %s, "features": %s, "corpus": %s, "artifacts": %s}' \
    "$t" "$elapsed" "$rc" "${execs:-null}" "${cov:-null}" "${ft:-null}" "${corp:-null}" "$findings" >>"$summary.tmp"
  echo "fuzz: $t exit $rc, ${execs:-?} executions, cov ${cov:-?}, $findings artifacts" >&2
done
printf '\n]\n' >>"$summary.tmp"
mv "$summary.tmp" "$summary"
echo "fuzz: summary in $summary" >&2
