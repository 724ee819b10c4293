#!/usr/bin/env bash
# The main job in one command: install the packages, build the tool, and generate a motion from a text
# prompt with the bundled model (models/flowcomotion-small), written as a BVH and a self-contained HTML viewer.
#   scripts/demo.sh ["prompt"] [OUT_PREFIX]      e.g. scripts/demo.sh "a person walks forward, then turns left" walk
# Writes OUT_PREFIX.bvh and OUT_PREFIX.html (default prefix: motion). Extra options for `flowcomotion
# generate` can be passed in FCM_GENERATE_ARGS, e.g. FCM_GENERATE_ARGS="--seconds 6 --seed 3".
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
prompt=${1:-"a person walks forward, then turns left"}
prefix=${2:-motion}
now() { date +%s.%N; }
took() { awk -v a="$1" -v b="$2" 'BEGIN { printf "%.0f s", b - a }'; }
# Only the build's packages (not the tests' Blender, Chromium, PyTorch), and only what generating needs: the
# tool with its generate, convert and view commands (FCM_TOOL_GENERATE_ONLY), without tests and benchmarks.
# The first motion is what this command is for; scripts/test.sh later configures the same build directory with
# every command and the tests.
t0=$(now)
"$here/scripts/setup.sh" --build-only
t1=$(now)
(cd "$here" && cmake --preset default -DFCM_BUILD_TESTS=OFF -DFCM_BUILD_BENCHMARKS=OFF -DFCM_TOOL_GENERATE_ONLY=ON >/dev/null)
cmake --build "$here/build" --target flowcomotion -j "$(nproc)"
t2=$(now)
# shellcheck disable=SC2086
"$here/build/examples/flowcomotion" generate --text "$prompt" ${FCM_GENERATE_ARGS:-} \
  --out "$prefix.bvh" --out "$prefix.html"
t3=$(now)
echo "demo: wrote $prefix.bvh and $prefix.html (open the .html in a browser; import the .bvh in Blender)"
echo "demo: packages $(took "$t0" "$t1"), build $(took "$t1" "$t2"), generate $(took "$t2" "$t3")"
