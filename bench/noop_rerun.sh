#!/usr/bin/env bash
# No-op rerun of a 20-stage chain: volgrasp vs GNU make and DVC, side by side on this
# machine (`volgrasp --version` is the process start alone).
# Installs DVC into bench/.venv (not needed by CI). Usage: bash bench/noop_rerun.sh
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
cargo build --release -q
[ -x bench/.venv/bin/dvc ] || { python3 -m venv bench/.venv && bench/.venv/bin/pip install -q "dvc==3.67.*" || bench/.venv/bin/pip install -q dvc; }
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

# volgrasp: objects → split_1 → … → split_N-1 (N stages, each reading the previous table).
chain() { # N: writes $work/chainN.toml and runs it once into $work/vg-cache
  {
    printf '[pipeline]\nname = "chain%d"\n\n[stage.s0]\nkind = "objects"\nper_category = 1\nsegments = 6\n' "$1"
    for i in $(seq 1 $(($1 - 1))); do printf '\n[stage.s%d]\nkind = "split"\nin = { objects = "s%d" }\n' "$i" $((i - 1)); done
  } > "$work/chain$1.toml"
  "$root/target/release/volgrasp" run "$work/chain$1.toml" --cache "$work/vg-cache" > /dev/null 2>&1
  # A fully cached rerun leaves its no-op memo once what it rests on has settled (src/noop.rs).
  sleep 2.5
  "$root/target/release/volgrasp" run "$work/chain$1.toml" --cache "$work/vg-cache" > /dev/null 2>&1
}
chain 20

# DVC: the same shape, each stage a trivial command reading the previous stage's output.
mkdir "$work/dvc" && cd "$work/dvc" && git init -q && "$root/bench/.venv/bin/dvc" init -q
{
  echo "stages:"
  echo "  s0:"; echo "    cmd: echo 0 > out0"; echo "    outs: [out0]"
  for i in $(seq 1 19); do
    echo "  s$i:"; echo "    cmd: cat out$((i - 1)) > out$i && echo $i >> out$i"; echo "    deps: [out$((i - 1))]"; echo "    outs: [out$i]"
  done
} > dvc.yaml
"$root/bench/.venv/bin/dvc" repro -q > /dev/null

measure() { # prints median wall ms and median CPU s of 11 runs of "$@" (removing $FORGET first)
  python3 - "$@" <<'PY'
import os, resource, shutil, subprocess, sys, time
walls, cpus = [], []
for _ in range(11):
    if os.environ.get("FORGET"):
        shutil.rmtree(os.environ["FORGET"], ignore_errors=True)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
    walls.append(time.perf_counter() - t)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpus.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
walls.sort(); cpus.sort()
print(f"{walls[5]*1000:8.1f} ms wall  {cpus[5]:6.3f} s CPU")
PY
}
# GNU make: the floor, 20 files in a chain, each made from the previous one.
mkdir "$work/make"
{
  echo "all: out19"; printf 'out0:\n\techo 0 > out0\n'
  for i in $(seq 1 19); do printf 'out%d: out%d\n\tcat out%d > out%d\n' "$i" $((i - 1)) $((i - 1)) "$i"; done
} > "$work/make/Makefile"
make -s -C "$work/make" > /dev/null

# volgrasp, its bare start and make in turn, 41 rounds, so that the machine's load shifts
# each alike; then DVC alone (it takes a second a run).
echo "no-op rerun, 20-stage chain (41 interleaved rounds: min, median):"
python3 - "$root/target/release/volgrasp" "$work" <<'PY'
import shutil, subprocess, sys, time
volgrasp, work = sys.argv[1], sys.argv[2]
run = [volgrasp, "run", f"{work}/chain20.toml", "--cache", f"{work}/vg-cache"]
commands = {
    "volgrasp": run,
    "volgrasp --version": [volgrasp, "--version"],
    "make": ["make", "-s", "-C", f"{work}/make"],
    "make --version": ["make", "--version"],
    # The first rerun after a change: no memo yet, so it plans, reads every manifest and
    # writes the memo that the next round's rerun uses.
    "volgrasp, no memo": run,
}
walls = {name: [] for name in commands}
for _ in range(41):
    for name, command in commands.items():
        if name == "volgrasp, no memo":
            shutil.rmtree(f"{work}/vg-cache/noop")
        t = time.perf_counter()
        subprocess.run(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True)
        walls[name].append(time.perf_counter() - t)
for name, w in walls.items():
    w.sort()
    print(f"  {name:19} {w[0] * 1000:6.2f} ms  {w[20] * 1000:6.2f} ms")
PY
echo "no-op rerun, 20-stage chain (median of 11):"
printf '  dvc repro          '; measure "$root/bench/.venv/bin/dvc" repro -q
echo "no-op rerun of long chains, volgrasp alone (median of 11):"
for n in 1000 4000; do
  chain "$n"
  printf '  %4d stages        ' "$n"; measure "$root/target/release/volgrasp" run "$work/chain$n.toml" --cache "$work/vg-cache"
  printf '  %4d, no memo      ' "$n"; FORGET="$work/vg-cache/noop" measure "$root/target/release/volgrasp" run "$work/chain$n.toml" --cache "$work/vg-cache"
done
# The paper pipeline's no-op, only on a cache that already holds its run (a cold one would
# run it: hours): PAPER_CACHE=DIR bash bench/noop_rerun.sh
if [ -n "${PAPER_CACHE:-}" ]; then
  cd "$root"
  printf '  volgrasp paper.toml'; measure "$root/target/release/volgrasp" run pipelines/paper.toml --cache "$PAPER_CACHE"
fi
