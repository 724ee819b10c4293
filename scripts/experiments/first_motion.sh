#!/usr/bin/env bash
# Time to the first motion (issue 16, target 4), measured on a clean Debian 12 system: a minimal bookworm
# made by debootstrap, entered with chroot, so the packages are installed from nothing on this machine's CPU.
#   sudo scripts/experiments/first_motion.sh [REV] [OUT.json]     (default REV: HEAD; needs root and debootstrap)
# Untimed: the system itself, and git + CA certificates (what the user's `git clone` already needed). Timed,
# one after the other: `git clone` of REV from this checkout, then `scripts/demo.sh` as the README gives it
# (its package step, configure, build, generate). Writes the phases in seconds as JSON (stdout or OUT.json),
# and leaves nothing behind (the system lives under a temporary directory, removed at exit).
set -euo pipefail
here=$(cd "$(dirname "$0")/../.." && pwd)
rev=${1:-HEAD}
out=${2:-}
[ "$(id -u)" -eq 0 ] || { echo "first_motion: needs root (debootstrap, chroot, mount)" >&2; exit 1; }
command -v debootstrap >/dev/null || { echo "first_motion: needs debootstrap (apt-get install debootstrap)" >&2; exit 1; }
commit=$(git -C "$here" rev-parse "$rev")

root=$(mktemp -d /var/tmp/fcm-first-motion.XXXXXX)
cleanup() {
  for m in src dev proc; do mountpoint -q "$root/$m" && umount "$root/$m"; done
  rm -rf --one-file-system "$root"
}
trap cleanup EXIT

debootstrap --variant=minbase bookworm "$root" http://deb.debian.org/debian >"$root.debootstrap.log" 2>&1 ||
  { cat "$root.debootstrap.log" >&2; exit 1; }
rm -f "$root.debootstrap.log"
cp /etc/resolv.conf "$root/etc/resolv.conf"
mkdir -p "$root/src"
mount -t proc proc "$root/proc"
mount --bind /dev "$root/dev"
mount --bind "$here" "$root/src"
chroot "$root" bash -c 'apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends git ca-certificates >/dev/null &&
  git config --global --add safe.directory /src && git config --global --add safe.directory /src/.git &&
  rm -rf /var/lib/apt/lists/*'  # a fresh machine's package lists are stale: demo.sh's setup step updates them

# shellcheck disable=SC2016
chroot "$root" env -i PATH=/usr/sbin:/usr/bin:/sbin:/bin HOME=/root bash -c '
  set -euo pipefail
  now() { date +%s.%N; }
  t0=$(now)
  git clone -q /src /root/fcm && git -C /root/fcm checkout -q '"$commit"'
  t1=$(now)
  cd /root && fcm/scripts/demo.sh "a person walks forward, then turns left" motion >/root/demo.log 2>&1 || { cat /root/demo.log >&2; exit 1; }
  t2=$(now)
  test -s /root/motion.bvh && test -s /root/motion.html
  echo "$t0 $t1 $t2"' >"$root/times"
read -r t0 t1 t2 <"$root/times"
# demo.sh's own phase line ("demo: packages 17 s, build 61 s, generate 1 s"), when its version prints one.
json=$(/usr/bin/python3 -c '
import json, os, re, sys
t0, t1, t2 = map(float, sys.argv[1:4])
result = {"commit": sys.argv[4], "date": sys.argv[5], "nproc": os.cpu_count(),
          "clone_s": round(t1 - t0, 1), "demo_s": round(t2 - t1, 1), "total_s": round(t2 - t0, 1)}
phases = re.search(r"demo: packages (\d+) s, build (\d+) s, generate (\d+) s", open(sys.argv[6]).read())
if phases:
    result.update(dict(zip(["packages_s", "build_s", "generate_s"], map(int, phases.groups()))))
print(json.dumps(result, indent=1))
' "$t0" "$t1" "$t2" "$commit" "$(date -u +%Y-%m-%dT%H:%M:%SZ)" "$root/root/demo.log")
if [ -n "$out" ]; then printf '%s\n' "$json" >"$out"; else printf '%s\n' "$json"; fi
