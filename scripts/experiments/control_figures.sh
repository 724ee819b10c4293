#!/usr/bin/env bash
# The rendered examples of docs/control.md, from the bundled model, through the viewer in headless Chromium:
#   docs/control-edit.png       a real walk (left) and the same walk with its upper body regenerated over
#                               2-4.5 s for "a person waves both hands" (right), frame 65 of both
#   docs/control-keyframes.png  an 8 s in-between of three frames of the real walk (at 0, 3 and 6 s) for
#                               "a person walks forward": frames 0, 60 and 120 (the keys) and 90 (generated)
#   scripts/experiments/control_figures.sh [BIN]      (BIN default build/examples/flowcomotion)
set -euo pipefail
here=$(cd "$(dirname "$0")/../.." && pwd)
bin=${1:-$here/build/examples/flowcomotion}
walk=${FCM_DATA_DIR:-$here/../shared/data}/bandai/dataset-1/data/dataset-1_walk_normal_001.bvh
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$bin" view --skeleton bandai --caption "the real walk" "$walk" --output "$tmp/walk.html"
"$bin" generate --quiet --edit "$walk" --skeleton bandai --edit-joints upper --edit-range 2:4.5 \
  --text "a person waves both hands" --seed 0 --out "$tmp/edit.html"
"$bin" generate --quiet --text "a person walks forward" --seconds 8 --seed 0 --skeleton bandai \
  --keyframe "$walk#0@0" --keyframe "$walk#60@3" --keyframe "$walk#120@6" --out "$tmp/keys.html"
frame() { echo "<iframe src=\"$1\" width=\"$2\" height=\"460\" style=\"border:0\"></iframe>"; }
view="yaw=60&pitch=15&distance=4"
{ echo "<html><body style=\"margin:0;display:flex\">"
  frame "walk.html?frame=65&$view" 600; frame "edit.html?frame=65&$view" 600
  echo "</body></html>"; } > "$tmp/edit-pair.html"
{ echo "<html><body style=\"margin:0;display:flex\">"
  for f in 0 60 90 120; do frame "keys.html?frame=$f&$view" 300; done
  echo "</body></html>"; } > "$tmp/keys-row.html"
shot() {
  chromium --headless --disable-gpu --no-sandbox --hide-scrollbars --allow-file-access-from-files \
    --virtual-time-budget=4000 --window-size="$2",460 --screenshot="$3" "file://$tmp/$1" 2> /dev/null
}
shot edit-pair.html 1200 "$here/docs/control-edit.png"
shot keys-row.html 1200 "$here/docs/control-keyframes.png"
echo "wrote docs/control-edit.png and docs/control-keyframes.png"
