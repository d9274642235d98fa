#!/usr/bin/env bash
# A cache on a full disk: runs on tmpfs filesystems too small for the pipeline must fail
# with a clear error (no panic), leave a cache that `verify` accepts, and finish once the
# space is there. Needs root (it mounts tmpfs). Usage: sudo bash bench/full_disk.sh
# Prints one line per size: the exit code, whether verify passed, the temporary files left
# behind, and the error line; then the count of failures, which must be 0.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
cargo build --release -q
bin="$root/target/release/volgrasp"
work="$(mktemp -d)"
mnt="$work/disk"
mkdir -p "$mnt"
trap 'umount "$mnt" 2>/dev/null || true; rm -rf "$work"' EXIT

cat > "$work/p.toml" <<'TOML'
[pipeline]
name = "full"
seed = 5

[stage.objects]
kind = "objects"
per_category = 2
segments = 16

[stage.scans]
kind = "scans"
in = { objects = "objects" }
views = 8
resolution = [128, 128]
keep_depth = true

[stage.voxels]
kind = "voxels"
in = { objects = "objects" }

[stage.partials]
kind = "partials"
in = { scans = "scans", voxels = "voxels" }
TOML

failures=0
for size in 64k 256k 512k 1m 4m; do
  mount -t tmpfs -o size=$size tmpfs "$mnt"
  set +e
  "$bin" --cache "$mnt/cache" run "$work/p.toml" > "$work/out" 2> "$work/err"
  code=$?
  "$bin" --cache "$mnt/cache" verify > "$work/verify" 2>&1
  verified=$?
  set -e
  if grep -q panicked "$work/err"; then failures=$((failures + 1)); fi
  # A failed write removes its temporary file rather than leave it to fill the disk.
  left=$(find "$mnt/cache/tmp" -type f 2>/dev/null | wc -l)
  if [ "$left" -ne 0 ]; then failures=$((failures + 1)); fi
  if [ "$verified" -ne 0 ] && [ -d "$mnt/cache" ]; then failures=$((failures + 1)); fi
  printf '%-5s exit %s, verify %s, %s temporary files left: %s\n' "$size" "$code" \
    "$([ "$verified" -eq 0 ] && echo ok || echo FAILED)" "$left" \
    "$(grep -m1 -i 'error' "$work/err" | cut -c1-140)"
  # The same cache, moved to a disk with room, finishes the run.
  if [ "$code" -ne 0 ] && [ -d "$mnt/cache" ]; then
    cp -a "$mnt/cache" "$work/roomy"
    if ! "$bin" --cache "$work/roomy" run "$work/p.toml" > /dev/null 2>&1; then
      failures=$((failures + 1)); echo "      the resumed run failed"
    fi
    rm -rf "$work/roomy"
  fi
  umount "$mnt"
done
echo "failures: $failures"
[ "$failures" -eq 0 ]
