#!/usr/bin/env bash
# The quickstart's R-GAN and the classical baselines on real meshes it never saw: mechanical
# parts and other shapes from CGAL's data (Debian's libcgal-demo), each scaled to a
# bounding-box diagonal of 12 cm and scanned like the quickstart objects. Runs the
# quickstart pipeline with these stages added (its own stages come from the cache when it
# has run there). Usage: bash bench/real_meshes.sh [CACHE]   (default ./cache)
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cache="$(realpath -m "${1:-$root/cache}")"
work="$root/target/real-meshes"
mkdir -p "$work"
cd "$work"
if [ ! -d data ]; then
  apt-get download libcgal-demo >/dev/null
  dpkg-deb -x libcgal-demo_*.deb deb
  mkdir -p data && tar -xzf deb/usr/share/doc/libcgal-dev/data.tar.gz -C data
fi
# Parts a robot would grasp: gears, couplings, rotors, a spool, a fan disk, an anchor, a
# blade, a turbine, a handle, a knot; one category, never trained on.
python3 - "$work" <<'PY'
import pathlib, sys
work = pathlib.Path(sys.argv[1])
names = ["pinion", "couplingdown", "rotor", "spool", "fandisk", "anchor_dense", "blade",
         "turbine", "handle", "knot1", "cylinder", "mushroom"]
out = work / "meshes" / "real_parts"
out.mkdir(parents=True, exist_ok=True)
found = {p.stem: p for p in (work / "data").rglob("*.off")}
for name in names:
    words = [w for line in found[name].read_text().splitlines()
             for w in line.split("#")[0].split()]
    if words[0].upper().endswith("OFF"):
        words = words[1:]
    nv, nf = int(words[0]), int(words[1])
    at = 3
    v = [[float(x) for x in words[at + 3 * i: at + 3 * i + 3]] for i in range(nv)]
    at += 3 * nv
    faces = []
    for _ in range(nf):
        k = int(words[at])
        faces.append(words[at + 1: at + 1 + k])
        at += 1 + k
    lo = [min(p[i] for p in v) for i in range(3)]
    hi = [max(p[i] for p in v) for i in range(3)]
    centre = [(a + b) / 2 for a, b in zip(lo, hi)]
    scale = 0.12 / sum((b - a) ** 2 for a, b in zip(lo, hi)) ** 0.5
    lines = ["OFF", f"{nv} {nf} 0"]
    lines += [" ".join(f"{(p[i] - centre[i]) * scale:.6f}" for i in range(3)) for p in v]
    lines += [f"{len(f)} {' '.join(f)}" for f in faces]
    (out / f"{name}.off").write_text("\n".join(lines) + "\n")
print(f"{len(names)} meshes in {out}")
PY
# The quickstart, with the same scans, grids and baselines for the real parts.
{
  cat "$root/pipelines/quickstart.toml"
  cat <<TOML

[stage.real_objects]
kind = "objects"
source = { dir = "$work/meshes" }

[stage.real_scans]
kind = "scans"
in = { objects = "real_objects" }
views = 8
resolution = [128, 128]
elevation_deg = 20.0
depth_noise_m = 0.001
dropout = 0.01

[stage.real_voxels]
kind = "voxels"
in = { objects = "real_objects", scans = "real_scans" }
size = 32
box = "fit"

[stage.real_partials]
kind = "partials"
in = { scans = "real_scans", voxels = "real_voxels" }

[stage.real_split]
kind = "split"
in = { objects = "real_objects" }
unseen = ["real_parts"]

[stage.real_rgan]
kind = "reconstruct"
in = { model = "train.model", partials = "real_partials", targets = "real_voxels", split = "real_split" }

[stage.real_carving]
kind = "space_carving"
in = { scans = "real_scans", voxels = "real_voxels", split = "real_split" }

[stage.real_input]
kind = "partial_input"
in = { partials = "real_partials", split = "real_split" }

[stage.real_metrics]
kind = "metrics"
in = { reconstructions = ["real_rgan", "real_carving", "real_input"], truth = "real_voxels" }
TOML
} > "$work/quickstart_real.toml"
"$root/target/release/volgrasp" run "$work/quickstart_real.toml" --cache "$cache" real_metrics 2>&1 | grep -E "real_metrics|error|warning" || true
