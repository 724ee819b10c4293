#!/usr/bin/env bash
# Installs every Debian package that building, testing and benchmarking fcm needs, and any named as arguments.
#   scripts/setup.sh [--build-only] [PACKAGE...]
# --build-only: just what building the library and the flowcomotion tool needs (scripts/demo.sh: the first
# motion should not wait for Blender, Chromium and PyTorch, which only the tests use).
# Idempotent: prints nothing and changes nothing when all of them are present. Needs root (or sudo) only when installing.
set -euo pipefail

build_only=0
if [ "${1:-}" = "--build-only" ]; then
  build_only=1
  shift
fi

packages=(
  g++ cmake ninja-build pkg-config
  libeigen3-dev xtensor-dev xtl-dev librange-v3-dev nlohmann-json3-dev libcli11-dev
)
test_packages=(
  catch2 libbenchmark-dev
  # the PyTorch peer of the parity tests and side-by-side benchmarks; OpenBLAS so torch does not fall back
  # to the reference BLAS that Debian installs by default
  python3-torch python3-numpy libopenblas0-pthread
  # the NumPy/SciPy references of the evaluation metrics (scipy.linalg.sqrtm for FID)
  python3-scipy
  # third-party checks of our outputs: Blender imports exported BVH; headless Chromium renders the viewer
  blender chromium fonts-dejavu-core
  # data-parallel training (the optional fcm::mpi component; docs/distributed.md) and its mpirun tests
  openmpi-bin libopenmpi-dev
)
# The Khronos glTF validator runs on Node.js (install_gltf_validator below); Debian's nodejs and npm unless
# the machine has a node and npm already (this kind of machine comes with NodeSource's, which conflict).
if ! command -v node >/dev/null || ! command -v npm >/dev/null; then
  test_packages+=(nodejs npm)
fi
[ "$build_only" -eq 1 ] || packages+=("${test_packages[@]}")
# Extra packages a script needs beyond these (scripts/fuzz.sh: clang), as arguments.
packages+=("$@")

# The Khronos glTF validator (npm registry), which the tests run on our glTF files: pinned in
# tests/gltf/package-lock.json, installed into tests/gltf/node_modules with Debian's Node.js and npm.
install_gltf_validator() {
  [ "$build_only" -eq 0 ] || return 0
  local dir
  dir="$(cd "$(dirname "$0")/.." && pwd)/tests/gltf"
  [ -f "$dir/node_modules/gltf-validator/package.json" ] && return 0
  echo "setup: installing the glTF validator (npm ci in tests/gltf)"
  npm ci --prefix "$dir" --no-audit --no-fund --loglevel=error >/dev/null
}

missing=()
for p in "${packages[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -eq 0 ]; then
  install_gltf_validator
  exit 0
fi

echo "setup: installing ${missing[*]}"
sudo=""
if [ "$(id -u)" -ne 0 ]; then
  command -v sudo >/dev/null || { echo "setup: need root or sudo to install: ${missing[*]}" >&2; exit 1; }
  sudo=sudo
fi
export DEBIAN_FRONTEND=noninteractive
$sudo apt-get update -qq
$sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
install_gltf_validator
echo "setup: done"
