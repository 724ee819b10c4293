#!/usr/bin/env bash
# Seconds per generated motion of each (solver, steps) row of solvers.sh, measured apart from the metrics (an
# evaluation's own clock includes the evaluator and whatever else shares the machine): `generate --batch 32`
# of 120-frame motions, REPEATS times per row (default 3), the median printed as one TSV line per row
# (solver, steps, network evaluations, median s per motion, every repeat's s per motion).
#   scripts/experiments/solver_timing.sh > docs/results/solvers/timing.tsv
# Environment: MODEL, BIN, ROWS (as solvers.sh), THREADS (default 2), REPEATS (default 3).
set -euo pipefail
here=$(cd "$(dirname "$0")/../.." && pwd)
bin=${BIN:-$here/build-native/examples/flowcomotion}
model=${MODEL:-$here/models/flowcomotion-small}
rows=${ROWS:-"euler:40 euler:20 euler:10 euler:5 heun:10 heun:5 heun:3 midpoint:10 midpoint:5 midpoint:3 rk4:5 rk4:3"}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
printf 'solver\tsteps\tevaluations\tmedian_s_per_motion\trepeats_s_per_motion\n'
for row in $rows; do
  solver=${row%%:*} steps=${row##*:}
  case $solver in euler) per=1 ;; rk4) per=4 ;; *) per=2 ;; esac
  times=()
  for _ in $(seq "${REPEATS:-3}"); do
    start=$(date +%s.%N)
    "$bin" generate --model "$model" --text "a person walks forward, then turns left" --frames 120 --batch 32 \
      --threads "${THREADS:-2}" --solver "$solver" --steps "$steps" --quiet --out "$tmp/m.npy" > /dev/null
    times+=("$(/usr/bin/python3 -c "print(($(date +%s.%N) - $start) / 32)")")
  done
  median=$(printf '%s\n' "${times[@]}" | sort -g | awk '{a[NR]=$1} END {print a[int((NR+1)/2)]}')
  printf '%s\t%s\t%s\t%.4f\t%s\n' "$solver" "$steps" "$((steps * per))" "$median" "$(printf '%.4f ' "${times[@]}")"
done
