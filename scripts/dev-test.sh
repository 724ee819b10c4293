#!/usr/bin/env bash
# Builds and runs ONE test file on its own, for a quick edit-compile loop that does not touch build/:
#   scripts/dev-test.sh tests/nn_layers_test.cpp [catch2 args...]
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
src=$1; shift
out=${TMPDIR:-/tmp}/fcm-dev-$(basename "$src" .cpp)
g++ -std=c++20 -O1 -g -Wall -Wextra -I"$here/include" -I/usr/include/eigen3 \
  -DFCM_TEST_FIXTURES_DIR="\"$here/tests/parity/fixtures\"" \
  -DFCM_TEST_DATA_DIR="\"$here/../shared/data\"" -DFCM_TEST_GOLDEN_DIR="\"$here/../shared/golden\"" \
  "$src" -o "$out" -lCatch2WithMain
"$out" "$@"
