"""How a pipeline's wall time falls with N Slurm nodes, simulated from measured stage times.

Reads a pipeline's stage times (`volgrasp status --json`: each fresh stage's recorded
seconds) and its graph (`volgrasp dag --format dot`), then schedules it as
`--executor slurm` would: each heavy stage (kinds rgan.train, reconstruct, grasp.train,
grasp.eval) is a job on a node of its own, costing its time plus a per-job overhead;
light stages run in the driving process (two at a time, as on a 2-core machine). Nodes
are assumed as fast as the machine that measured the stages. This is a simulation, not a
run on N nodes: one node exists here.

    python3 bench/slurm_nodes.py pipelines/quickstart.toml [OVERHEAD_S]

`VOLGRASP_BIN` names another build (e.g. one with `--features tch`, whose trainings the
cache holds) and `VOLGRASP_CACHE` another cache.
"""

import json
import os
import re
import subprocess
import sys

HEAVY = {"rgan.train", "reconstruct", "grasp.train", "grasp.eval"}


def volgrasp(*args):
    program = os.environ.get("VOLGRASP_BIN", "target/release/volgrasp")
    return subprocess.run([program, *args], check=True, capture_output=True, text=True).stdout


def simulate(stages, edges, nodes, overhead, local_slots=2):
    parents = {name: [a for a, b in edges if b == name] for name in stages}
    done, running, t = {}, [], 0.0  # running: (end, name, uses_node)
    while len(done) < len(stages):
        busy_nodes = sum(1 for _, _, node in running if node)
        busy_local = sum(1 for _, _, node in running if not node)
        started = False
        for name, (kind, seconds) in stages.items():
            if name in done or any(name == r[1] for r in running):
                continue
            if not all(p in done for p in parents[name]):
                continue
            heavy = kind in HEAVY
            if heavy and busy_nodes < nodes:
                running.append((t + seconds + overhead, name, True))
                busy_nodes += 1
                started = True
            elif not heavy and busy_local < local_slots:
                running.append((t + seconds, name, False))
                busy_local += 1
                started = True
        if not started or not any(True for _ in running):
            running.sort()
            end, name, _ = running.pop(0)
            t = end
            done[name] = end
    return max(done.values())


def main():
    pipeline = sys.argv[1]
    overhead = float(sys.argv[2]) if len(sys.argv) > 2 else 0.6
    status = json.loads(volgrasp("status", pipeline, "--json"))
    stages = {s["name"]: (s["kind"], s["seconds"]) for s in status["stages"]}
    edges = re.findall(r'"([^"]+)" -> "([^"]+)"', volgrasp("dag", pipeline, "--format", "dot"))
    serial = sum(seconds for _, seconds in stages.values())
    print(f"{pipeline}: {len(stages)} stages, {serial:.0f} s of stage time one after another; "
          f"per-job overhead {overhead} s")
    print("| nodes | wall time (s) | speed-up over 1 node |")
    print("| --- | --- | --- |")
    one = simulate(stages, edges, 1, overhead)
    for nodes in [1, 2, 3, 4, 8]:
        wall = simulate(stages, edges, nodes, overhead)
        print(f"| {nodes} | {wall:.0f} | {one / wall:.2f}× |")


main()
