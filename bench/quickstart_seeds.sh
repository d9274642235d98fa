#!/usr/bin/env bash
# The quickstart's reconstruction results over several seeds: each seed draws other
# objects, another split and other initial weights. Runs `metrics` (and what it needs) of
# the base and of each variant in $VARIANTS (default: with_discriminator paper_rgan) per
# seed, then prints mean ± standard deviation of IoU per method, split and view count.
#
#   bench/quickstart_seeds.sh [SEED…]      (default: 7 8 9; about 7 minutes a seed on 2 cores)
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -gt 0 ]; then seeds=("$@"); else seeds=(7 8 9); fi
cargo build --release --quiet
bin=target/release/volgrasp
work=$(mktemp -d)
cache=${VOLGRASP_CACHE:-cache}
for seed in "${seeds[@]}"; do
  file="$work/quickstart_seed$seed.toml"
  sed "s/^seed = .*/seed = $seed/" pipelines/quickstart.toml > "$file"
  for variant in base ${VARIANTS:-with_discriminator paper_rgan}; do
    "$bin" --cache "$cache" run "$file" metrics --variant "$variant" > /dev/null
    "$bin" --cache "$cache" show "$file" metrics --variant "$variant" --output by_category --format csv \
      | sed "s/^/$seed,$variant,/" >> "$work/all.csv"
  done
done
python3 - "$work/all.csv" "${seeds[@]}" <<'EOF'
import csv, statistics, sys
from collections import defaultdict
rows = list(csv.reader(open(sys.argv[1])))
header = next(r for r in rows if r[2] == "method")[2:]
cells = defaultdict(list)
for r in rows:
    if r[2] == "method":
        continue
    d = dict(zip(header, r[2:]))
    if d["category"] != "all":
        continue
    if r[1] != "base" and d["method"] != "rgan":
        continue  # the baselines are the same in every variant
    method = d["method"] + (f" ({r[1]})" if r[1] != "base" else "")
    cells[(d["split"], method, int(d["views"]))].append(100 * float(d["iou"]))
views = sorted({k[2] for k in cells})
print(f"mean IoU % ± standard deviation over seeds {', '.join(sys.argv[2:])}")
print("| split | method | " + " | ".join(f"{v} views" for v in views) + " |")
print("| --- | --- |" + " --- |" * len(views))
for split in ["validation", "test", "unseen"]:
    for method in sorted({k[1] for k in cells if k[0] == split}):
        line = []
        for v in views:
            xs = cells.get((split, method, v), [])
            sd = statistics.stdev(xs) if len(xs) > 1 else float("nan")
            line.append(f"{statistics.mean(xs):.1f} ± {sd:.1f} (n={len(xs)})" if xs else "—")
        print(f"| {split} | {method} | " + " | ".join(line) + " |")
EOF
