#!/usr/bin/env bash
# The test command of the README: set up the machine, configure, build, and run every test.
#   scripts/test.sh            (portable Release build in build/)
#   PRESET=sanitize scripts/test.sh   (ASan + UBSan build in build-sanitize/)
set -euo pipefail
cd "$(dirname "$0")/.."
preset=${PRESET:-default}
scripts/setup.sh
cmake --preset "$preset" >/dev/null
cmake --build --preset "$preset" -j "$(nproc)"
ctest --preset "$preset" -j "$(nproc)"
