#!/usr/bin/env bash
# Downloads the public datasets the tests and tools use into DIR, in the layout of the shared data folder
# that tests/support/paths.hpp expects (FCM_DATA_DIR=DIR, or configure with -DFCM_DATA_DIR=DIR):
#
#   DIR/bandai/README.md
#   DIR/bandai/dataset-1/{LICENSE,README.md,README_Japanese.md,cfg/,data/}   BVH + JSON clips
#   DIR/bandai/dataset-2/{LICENSE,README.md,cfg/,data/}
#   DIR/humanml3d/{Mean.npy,Std.npy,evaluator_t2m_mean.npy,evaluator_t2m_std.npy,LICENSE_*}
#   DIR/sentencepiece/{test_model.model,botchan.txt,LICENSE_sentencepiece_Apache-2.0.txt}
#   DIR/LICENSES.md
#
#   scripts/fetch-data.sh [--subset] DIR
#
#   --subset   the same clips as the project's shared copy: dataset-2 takes 001-008 only (560 of its 2,902
#              clips) and no dataset-1 BVH over 4 MiB (dance-long). Default: everything.
#
# Sources and licences (also written to DIR/LICENSES.md):
#   bandai/        github.com/BandaiNamcoResearchInc/Bandai-Namco-Research-Motiondataset @ 74ead3b
#                  CC BY-NC 4.0 (dataset/*/LICENSE): non-commercial use only, attribution
#                  "Bandai Namco Research Inc." required.
#   humanml3d/Mean.npy, Std.npy
#                  github.com/EricGuo5513/HumanML3D, MIT (HumanML3D 263-d feature statistics)
#   humanml3d/evaluator_t2m_mean.npy, evaluator_t2m_std.npy
#                  github.com/GuyTevet/motion-diffusion-model dataset/t2m_mean.npy, t2m_std.npy, MIT
#                  (statistics that normalise the inputs of the Guo et al. T2M evaluator)
#   sentencepiece/ github.com/google/sentencepiece python/test/, Apache-2.0
#   cmu/ (not fetched here): six CMU Graphics Lab clips gathered from several repositories and KIT-ML
#                  annotations packaged by TMR; see the shared folder's LICENSES.md. Tests that need it
#                  say so when it is missing.
#
# The statistics and the SentencePiece files are located by their git blob ids (the exact bytes the tests
# were written against, wherever and whenever they were committed) and then checked by SHA-256, so a
# repository that moved or changed a file is reported instead of silently giving different numbers.
#
# Idempotent: repositories are cloned once into DIR/.sources (partial clones: blobs come on demand), a
# second run only checks out the pinned commits again, and a file is copied only when it is missing or
# differs. Needs git; git-lfs and unzip only if the Bandai repository ships its clips as LFS zip archives.
# Never run by the tests.
set -euo pipefail

usage() { sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'; }

subset=0
dir=""
while [ $# -gt 0 ]; do
  case "$1" in
    --subset) subset=1 ;;
    -h|--help) usage; exit 0 ;;
    -*) echo "fetch-data: unknown option '$1'" >&2; usage >&2; exit 2 ;;
    *) [ -z "$dir" ] || { echo "fetch-data: more than one DIR given" >&2; exit 2; }; dir=$1 ;;
  esac
  shift
done
[ -n "$dir" ] || { usage >&2; exit 2; }

# The environment may point at mirrors (FCM_BANDAI_URL, ...) or another Bandai revision (FCM_BANDAI_COMMIT).
BANDAI_URL=${FCM_BANDAI_URL:-https://github.com/BandaiNamcoResearchInc/Bandai-Namco-Research-Motiondataset.git}
BANDAI_COMMIT=${FCM_BANDAI_COMMIT:-74ead3b}
HUMANML3D_URL=${FCM_HUMANML3D_URL:-https://github.com/EricGuo5513/HumanML3D.git}
MDM_URL=${FCM_MDM_URL:-https://github.com/GuyTevet/motion-diffusion-model.git}
SPM_URL=${FCM_SENTENCEPIECE_URL:-https://github.com/google/sentencepiece.git}

# name  git-blob-id  sha256  (of the files the tests were written against)
BLOBS=(
  "humanml3d/Mean.npy 945f41b511d641e859134c5768dbb74ed808b4e9 26e136555dab04c94a129d446c26e6b9939cbf045fbf77bcf5462c1fb5a2001c"
  "humanml3d/Std.npy 30114b3f7b6335671d3ed97030d9668b7d435027 6565a65ed9b31e23c328829a309e1c482be8b85fd23b43d65451a9b19a917f40"
  "humanml3d/evaluator_t2m_mean.npy e754cba2fee3e20e6b0b11fe8d3ac24ae7b0214c 0bdb5ba69a3a9e34d71990db15bc535ebc024c8d95ddb5574196f96058faa7d3"
  "humanml3d/evaluator_t2m_std.npy c0ae831306536a16da5c499325588eb521fd3255 6a5f7d60301c9465972fc225f8ad0ee8f957e7720431189123eb6d15873a9557"
  "sentencepiece/test_model.model 20c1a06db1fa8bc41cf7ffd9edf79862fc3d82e9 4884d27bf50494e080aa99dbb868f27b68b6a3b6bd128da37ad6057c5e3cf5a2"
  "sentencepiece/botchan.txt ae480bd051afb427ac665d32ed2f8f5d6485c519 464bd5300c24fce16fcc4555d4231a57632caae4d0090ad6aa92854a3b227ba7"
)
# Where each file is expected in its repository, if its blob id cannot be fetched directly.
declare -A FALLBACK_PATH=(
  [humanml3d/Mean.npy]="HumanML3D/Mean.npy"
  [humanml3d/Std.npy]="HumanML3D/Std.npy"
  [humanml3d/evaluator_t2m_mean.npy]="dataset/t2m_mean.npy"
  [humanml3d/evaluator_t2m_std.npy]="dataset/t2m_std.npy"
  [sentencepiece/test_model.model]="python/test/test_model.model"
  [sentencepiece/botchan.txt]="python/test/botchan.txt"
)

say() { echo "fetch-data: $*"; }
die() { echo "fetch-data: error: $*" >&2; exit 1; }
command -v git >/dev/null || die "git is required"
command -v sha256sum >/dev/null || die "sha256sum is required"

mkdir -p "$dir"
dir=$(cd "$dir" && pwd)
src="$dir/.sources"
mkdir -p "$src"

# clone_or_update NAME URL REV [DIR...]: a partial clone (blobs fetched on demand) in $src/NAME that has
# REV; with DIRs, a sparse checkout of REV holding only those directories (and the top-level files),
# without, no working tree at all (files are read with `git show`).
clone_or_update() {
  local name=$1 url=$2 rev=$3 repo="$src/$1"
  shift 3
  if [ ! -d "$repo/.git" ]; then
    say "cloning $url into .sources/$name"
    GIT_LFS_SKIP_SMUDGE=1 git clone --quiet --filter=blob:none --no-checkout "$url" "$repo"
  elif ! git -C "$repo" cat-file -e "$rev^{commit}" 2>/dev/null; then
    say "updating .sources/$name"
    git -C "$repo" fetch --quiet origin
  else
    say ".sources/$name already has $rev"
  fi
  git -C "$repo" cat-file -e "$rev^{commit}" 2>/dev/null || die "$url has no commit $rev"
  if [ $# -gt 0 ]; then
    git -C "$repo" sparse-checkout set --cone "$@"
    GIT_LFS_SKIP_SMUDGE=1 git -C "$repo" -c advice.detachedHead=false checkout --quiet --force "$rev"
  fi
}

# install_file SRC DST: copies SRC over DST when DST is missing or differs (atomically: the new file is
# renamed into place); counts what it did.
installed=0
unchanged=0
install_file() {
  mkdir -p "$(dirname "$2")"
  if [ -f "$2" ] && cmp -s "$1" "$2"; then
    unchanged=$((unchanged + 1))
  else
    cp "$1" "$2.tmp.$$"
    mv -f "$2.tmp.$$" "$2"
    installed=$((installed + 1))
  fi
}

report() {  # report WHAT: one line per step, then reset the counters
  say "$1: $installed file(s) written, $unchanged already up to date"
  installed=0
  unchanged=0
}

tmp=$(mktemp)
trap 'rm -f "$tmp"' EXIT

# --- Bandai-Namco -------------------------------------------------------------------------------------
clone_or_update bandai "$BANDAI_URL" "$BANDAI_COMMIT" dataset
brepo="$src/bandai"
install_file "$brepo/README.md" "$dir/bandai/README.md"
for n in 1 2; do
  sub="$brepo/dataset/Bandai-Namco-Research-Motiondataset-$n"
  out="$dir/bandai/dataset-$n"
  [ -d "$sub" ] || die "the Bandai repository has no dataset/Bandai-Namco-Research-Motiondataset-$n at $BANDAI_COMMIT"
  for f in LICENSE README.md README_Japanese.md; do
    if [ -f "$sub/$f" ]; then install_file "$sub/$f" "$out/$f"; fi
  done
  for f in "$sub"/cfg/*.txt; do install_file "$f" "$out/cfg/$(basename "$f")"; done

  # The clips are loose files under data/ or, in some revisions, an LFS archive data.zip.
  clips="$sub/data"
  if ! compgen -G "$clips/*.bvh" >/dev/null; then
    [ -f "$sub/data.zip" ] || die "dataset-$n has neither data/*.bvh nor data.zip"
    command -v unzip >/dev/null || die "unzip is required for dataset-$n's data.zip (apt-get install unzip)"
    if ! unzip -tq "$sub/data.zip" >/dev/null 2>&1; then  # still an LFS pointer
      command -v git-lfs >/dev/null || die "dataset-$n ships its clips in Git LFS: install git-lfs (apt-get install git-lfs) and rerun"
      say "dataset-$n: fetching data.zip through git lfs"
      git -C "$brepo" lfs pull --include "dataset/Bandai-Namco-Research-Motiondataset-$n/data.zip"
    fi
    clips="$src/bandai-unzipped-$n"
    if [ ! -d "$clips" ] || [ "$sub/data.zip" -nt "$clips" ]; then
      rm -rf "$clips"
      mkdir -p "$clips"
      unzip -q "$sub/data.zip" -d "$clips"
    fi
  fi
  # Flatten: every dataset-N_*.bvh / .json, wherever the archive put it.
  while IFS= read -r -d '' f; do
    name=$(basename "$f")
    if [ "$subset" = 1 ]; then
      if [ "$n" = 2 ] && ! [[ "$name" =~ _00[1-8]\.(bvh|json)$ ]]; then continue; fi
      if [ "$n" = 1 ] && [[ "$name" == *.bvh ]] && [ "$(stat -c %s "$f")" -gt 4194304 ]; then continue; fi
    fi
    install_file "$f" "$out/data/$name"
  done < <(find "$clips" -type f \( -name "dataset-${n}_*.bvh" -o -name "dataset-${n}_*.json" \) -print0)
  count=$(find "$out/data" -maxdepth 1 -name '*.bvh' | wc -l)
  [ "$count" -gt 0 ] || die "no BVH clips found for dataset-$n"
  report "bandai/dataset-$n ($count BVH clips)"
done

# --- statistics and SentencePiece files, by blob id ---------------------------------------------------
clone_or_update humanml3d "$HUMANML3D_URL" origin/HEAD
clone_or_update mdm "$MDM_URL" origin/HEAD
clone_or_update sentencepiece "$SPM_URL" origin/HEAD
repo_of() {
  case "$1" in
    humanml3d/evaluator_*) echo "$src/mdm" ;;
    humanml3d/*) echo "$src/humanml3d" ;;
    sentencepiece/*) echo "$src/sentencepiece" ;;
    *) die "no repository for $1" ;;
  esac
}
for entry in "${BLOBS[@]}"; do
  read -r name blob sha <<<"$entry"
  repo=$(repo_of "$name")
  if ! git -C "$repo" cat-file blob "$blob" >"$tmp" 2>/dev/null; then
    path=${FALLBACK_PATH[$name]}
    say "$name: blob $blob not found in $(basename "$repo"); trying $path at the default branch"
    git -C "$repo" show "origin/HEAD:$path" >"$tmp" 2>/dev/null ||
      die "$name: $path does not exist in $(basename "$repo"); obtain it by hand (see the comments of this script)"
  fi
  got=$(sha256sum "$tmp" | cut -d' ' -f1)
  [ "$got" = "$sha" ] || die "$name: SHA-256 $got differs from the expected $sha (the upstream file changed)"
  install_file "$tmp" "$dir/$name"
done
for pair in "humanml3d:humanml3d/LICENSE_HumanML3D_MIT.txt" "mdm:humanml3d/LICENSE_MDM_MIT.txt" \
            "sentencepiece:sentencepiece/LICENSE_sentencepiece_Apache-2.0.txt"; do
  git -C "$src/${pair%%:*}" show origin/HEAD:LICENSE >"$tmp" || die "${pair%%:*} has no LICENSE file"
  install_file "$tmp" "$dir/${pair#*:}"
done
report "humanml3d/ and sentencepiece/ (checked by SHA-256)"

cat >"$tmp" <<'EOF'
# Data in this folder: sources and licences

Written by scripts/fetch-data.sh.

| folder | source | licence |
|---|---|---|
| bandai/dataset-1/, bandai/dataset-2/ | github.com/BandaiNamcoResearchInc/Bandai-Namco-Research-Motiondataset @ 74ead3b | CC BY-NC 4.0 (see each `LICENSE`): non-commercial use, attribution "Bandai Namco Research Inc." required |
| humanml3d/Mean.npy, Std.npy | github.com/EricGuo5513/HumanML3D | MIT |
| humanml3d/evaluator_t2m_mean.npy, evaluator_t2m_std.npy | github.com/GuyTevet/motion-diffusion-model (dataset/t2m_mean.npy, t2m_std.npy) | MIT |
| sentencepiece/ | github.com/google/sentencepiece (python/test) | Apache-2.0 |

Do not copy any of it into the project repository.
EOF
install_file "$tmp" "$dir/LICENSES.md"
report "LICENSES.md"
say "done: export FCM_DATA_DIR=$dir"
