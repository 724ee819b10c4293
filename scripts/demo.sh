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
# Only the build's packages (not the tests' Blender, Chromium, PyTorch), and only the tool's targets: the
# first motion is what this command is for. scripts/test.sh later turns the tests back on in the same build.
"$here/scripts/setup.sh" --build-only
(cd "$here" && cmake --preset default -DFCM_BUILD_TESTS=OFF -DFCM_BUILD_BENCHMARKS=OFF >/dev/null)
cmake --build "$here/build" --target flowcomotion -j "$(nproc)"
# shellcheck disable=SC2086
"$here/build/examples/flowcomotion" generate --text "$prompt" ${FCM_GENERATE_ARGS:-} \
  --out "$prefix.bvh" --out "$prefix.html"
echo "demo: wrote $prefix.bvh and $prefix.html (open the .html in a browser; import the .bvh in Blender)"
