#!/usr/bin/env bash
# Per-job overhead on Slurm, volgrasp against Snakemake, side by side on the same cluster:
# a chain of N jobs that each compute nothing (a job starts when the one before it ended),
# so the wall time divided by N is what a job costs beyond its work.
#   volgrasp:  objects, then N `split` stages with resources = { job = true }, --executor slurm
#   Snakemake: N rules in a chain, on its own Slurm executor plugin (2.8.0; it polls with
#              squeue here, since the single-node cluster has no accounting database for
#              sacct), and on `--executor cluster-generic` submitting with sbatch and
#              polling squeue through a status script.
# Needs a running cluster (.ci/start-slurm). Installs Snakemake into bench/.venv-snakemake.
# Usage: bash bench/slurm_overhead.sh [N]
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
n="${1:-10}"
cd "$root"
cargo build --release -q
venv="$root/bench/.venv-snakemake"
[ -d "$venv/lib/python3.11/site-packages/snakemake_executor_plugin_slurm" ] || {
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q "snakemake==9.27.1" "snakemake-executor-plugin-cluster-generic==1.0.9" \
    "snakemake-executor-plugin-slurm==2.8.0"
}
work="$(mktemp -d -p "$root/target")" # a folder the Slurm node sees (here: the same machine)
trap 'rm -rf "$work"' EXIT

# volgrasp
{
  printf '[pipeline]\nname = "jobs"\n\n[stage.s0]\nkind = "objects"\nper_category = 1\nsegments = 6\n'
  for i in $(seq 1 "$n"); do
    # Each its own params, so each its own key (a split of a split is otherwise the same).
    printf '\n[stage.s%d]\nkind = "split"\nin = { objects = "s%d" }\nvalidation_fraction = 0.1%03d\nresources = { job = true, cpus = 1, memory_gb = 0.5, time_minutes = 5 }\n' "$i" $((i - 1)) "$i"
  done
} > "$work/jobs.toml"
start=$(date +%s.%N)
"$root/target/release/volgrasp" --cache "$work/vg" --executor slurm run "$work/jobs.toml" > /dev/null 2>&1
vg=$(echo "$(date +%s.%N) - $start" | bc)

# Snakemake
mkdir "$work/smk" && cd "$work/smk"
cat > Snakefile <<EOF
rule all:
    input: "out$n"
rule first:
    output: "out0"
    shell: "echo 0 > {output}"
rule step:
    input: lambda w: f"out{int(w.i) - 1}"
    output: "out{i,[1-9][0-9]*}"
    shell: "cat {input} > {output}"
EOF
cat > status.sh <<'EOF'
#!/bin/bash
# A job is running while squeue lists it (this bench's jobs do not fail).
if [ -n "$(squeue -h -j "$1" -o %T 2>/dev/null)" ]; then echo running; else echo success; fi
EOF
chmod +x status.sh
smk() { # Snakemake on Slurm with extra flags; prints the wall seconds
  rm -rf out* slurm-*.out .snakemake
  local s=$(date +%s.%N)
  "$venv/bin/snakemake" -j 4 "$@" > /dev/null 2>&1
  echo "$(date +%s.%N) - $s" | bc
}
generic=(--executor cluster-generic --cluster-generic-submit-cmd "sbatch --parsable --mem=500M --time=5"
  --cluster-generic-status-cmd ./status.sh)
plugin=(--executor slurm --slurm-status-command squeue --default-resources mem_mb=500 runtime=5 slurm_partition=main)
# Snakemake's first job (out0) is a job too: n + 1 jobs, as volgrasp's chain runs s0 here.
smk_default=$(smk "${generic[@]}")
smk_fast=$(smk "${generic[@]}" --seconds-between-status-checks 0 --latency-wait 0)
plugin_default=$(smk "${plugin[@]}")
plugin_fast=$(smk "${plugin[@]}" --slurm-init-seconds-before-status-checks 1 --seconds-between-status-checks 0 --latency-wait 0)

per() { printf '%.2f' "$(echo "$1 / $2" | bc -l)"; }
echo "a chain of $n jobs on Slurm (wall s, and per job):"
echo "  volgrasp --executor slurm                          $(printf '%6.1f' "$vg") s   $(per "$vg" "$n") s/job"
echo "  snakemake cluster-generic, default polling         $(printf '%6.1f' "$smk_default") s   $(per "$smk_default" $((n + 1))) s/job"
echo "  snakemake, --seconds-between-status-checks 0 --latency-wait 0  $(printf '%6.1f' "$smk_fast") s   $(per "$smk_fast" $((n + 1))) s/job"
echo "  snakemake slurm plugin, default polling            $(printf '%6.1f' "$plugin_default") s   $(per "$plugin_default" $((n + 1))) s/job"
echo "  snakemake slurm plugin, --slurm-init-seconds-before-status-checks 1 --seconds-between-status-checks 0 --latency-wait 0  $(printf '%6.1f' "$plugin_fast") s   $(per "$plugin_fast" $((n + 1))) s/job"
