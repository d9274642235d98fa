"""Open3D on the inputs that `cargo bench -p volgrasp-geometry` wrote: the same 50k-triangle
mesh, camera and grid. Single thread, median of 21 runs. Also checks agreement.

    apt-get install libusb-1.0-0   # Open3D's wheel links it
    bench/.venv/bin/pip install open3d numpy
    cargo bench -p volgrasp-geometry && bench/.venv/bin/python bench/geometry_open3d.py
"""
import json, pathlib, statistics, time

import numpy as np
import open3d as o3d

d = pathlib.Path(__file__).resolve().parent.parent / "target" / "bench-geometry"
setup = json.loads((d / "setup.json").read_text())
mesh = o3d.io.read_triangle_mesh(str(d / "mesh.ply"))
scene = o3d.t.geometry.RaycastingScene()
scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))

w, h = setup["width"], setup["height"]
pose = np.array(setup["pose"]).reshape(4, 4)  # camera-to-object
u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
cam = np.stack([(u - setup["cx"]) / setup["fx"], (v - setup["cy"]) / setup["fy"], np.ones_like(u)], -1).reshape(-1, 3)
dirs = cam @ pose[:3, :3].T  # unnormalized: t_hit is then the depth along the optical axis
rays = np.concatenate([np.broadcast_to(pose[:3, 3], dirs.shape), dirs], 1).astype(np.float32)
rays = o3d.core.Tensor(rays)

def median_ms(f, runs=21):
    times = []
    for _ in range(runs):
        t = time.perf_counter(); f(); times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times)

depth_ms = median_ms(lambda: scene.cast_rays(rays, nthreads=1))
t_hit = scene.cast_rays(rays, nthreads=1)["t_hit"].numpy()
ours = np.fromfile(d / "depth.f32", dtype="<f4")
both = np.isfinite(t_hit) & (ours > 0)
print(f"open3d RaycastingScene 512x512:      {depth_ms:7.2f} ms; hit pixels {np.isfinite(t_hit).sum()} vs volgrasp {(ours > 0).sum()}, max |dz| {np.abs(t_hit[both] - ours[both]).max():.2e} m")

m = setup["grid_size"]
origin, voxel = np.array(setup["origin"]), setup["voxel"]
z, y, x = np.meshgrid(np.arange(m), np.arange(m), np.arange(m), indexing="ij")
centres = (np.stack([x, y, z], -1).reshape(-1, 3) + 0.5) * voxel + origin
centres = o3d.core.Tensor(centres.astype(np.float32))
occ_ms = median_ms(lambda: scene.compute_occupancy(centres, nthreads=1))
occ = scene.compute_occupancy(centres, nthreads=1).numpy().astype(bool)
ours_grid = np.unpackbits(np.fromfile(d / "grid.bits", dtype=np.uint8), bitorder="little")[: m**3].astype(bool)
print(f"open3d compute_occupancy 64^3:       {occ_ms:7.2f} ms; {occ.sum()} voxels vs volgrasp {ours_grid.sum()}, {np.count_nonzero(occ != ours_grid)} differ")
