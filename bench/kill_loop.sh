#!/usr/bin/env bash
# kill -9 at random moments: after each kill the cache must verify clean, and a final run
# must finish with every stage's output intact. Usage: bash bench/kill_loop.sh [TRIALS]
# Prints the trials, how many left a cache `verify` rejects, and how many left a rerun
# that failed; every count but the first must be 0.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
cargo build --release -q
bin="$root/target/release/volgrasp"
trials="${1:-30}"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

# Geometry, retrieval and grasp trials: a few seconds of work with many stages and writes.
cat > "$work/p.toml" <<'TOML'
[pipeline]
name = "killed"
seed = 5

[stage.objects]
kind = "objects"
per_category = 2
segments = 16

[stage.scans]
kind = "scans"
in = { objects = "objects" }
views = 4
resolution = [96, 96]

[stage.voxels]
kind = "voxels"
in = { objects = "objects" }

[stage.partials]
kind = "partials"
in = { scans = "scans", voxels = "voxels" }

[stage.kb]
kind = "kb"
per_class = 3
holdout = 0.34

[stage.kb_voxels]
kind = "voxels"
in = { objects = "kb.queries" }

[stage.retrieve]
kind = "retrieve"
in = { queries = "kb_voxels", kb = "kb", grasps = "kb.grasps" }
top_k = 1

[stage.grasp]
kind = "grasp.eval"
in = { objects = "kb.queries", parts = "kb.parts", matches = ["retrieve"] }
methods = ["ground_truth"]
trials = 2
tasks = ["lift"]
TOML

# How long a whole run takes, to kill within it.
start=$(date +%s%N)
"$bin" --cache "$work/timing" run "$work/p.toml" > /dev/null 2>&1
whole_ms=$(( ($(date +%s%N) - start) / 1000000 ))

corrupt=0
failed=0
for i in $(seq 1 "$trials"); do
  cache="$work/cache-$(( i % 3 ))"   # three caches, so kills land on half-filled ones too
  "$bin" --cache "$cache" run "$work/p.toml" > /dev/null 2>&1 &
  pid=$!
  sleep "$(python3 -c "import random; print(random.uniform(0, $whole_ms / 1000))")"
  kill -9 "$pid" 2> /dev/null || true
  wait "$pid" 2> /dev/null || true
  "$bin" --cache "$cache" verify > /dev/null 2>&1 || corrupt=$((corrupt + 1))
done
for c in 0 1 2; do
  "$bin" --cache "$work/cache-$c" run "$work/p.toml" > /dev/null 2>&1 || failed=$((failed + 1))
  "$bin" --cache "$work/cache-$c" verify > /dev/null 2>&1 || corrupt=$((corrupt + 1))
done
echo "kill -9 loop: $trials kills within a ${whole_ms} ms run; $corrupt rejected by verify; $failed reruns failed"
