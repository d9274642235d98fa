"""Open3D on the inputs that `cargo bench -p volgrasp-geometry` wrote: the same 50k-triangle
mesh, camera and grid. Single thread, median of 21 runs. Also checks agreement. Solid
voxels two ways: `compute_occupancy` (the call a user makes) and the column algorithm
volgrasp uses, written on Open3D's `list_intersections` (the same work).

    apt-get install libusb-1.0-0   # Open3D's wheel links it
    bench/.venv/bin/pip install open3d==0.19.0 numpy==2.4.6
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

# The same column algorithm as volgrasp on Open3D's own ray queries: one ray up each
# column of voxel centres, every crossing listed, a centre inside where an odd number of
# crossings lie below it (parity; volgrasp counts the winding number, which agrees on
# closed meshes like this one).
xs, ys = np.meshgrid(np.arange(m), np.arange(m), indexing="xy")  # column c = x + m * y
start_z = origin[2] - voxel
column_rays = np.zeros((m * m, 6), np.float32)
column_rays[:, 0] = ((xs.ravel() + 0.5) * voxel + origin[0])
column_rays[:, 1] = ((ys.ravel() + 0.5) * voxel + origin[1])
column_rays[:, 2] = start_z
column_rays[:, 5] = 1.0
column_rays = o3d.core.Tensor(column_rays)


def columns():
    hits = scene.list_intersections(column_rays, nthreads=1)
    splits = hits["ray_splits"].numpy()
    t = hits["t_hit"].numpy()
    column = np.repeat(np.arange(m * m), np.diff(splits))
    # The first voxel whose centre lies above each crossing.
    first_above = np.clip(np.ceil((start_z + t - origin[2]) / voxel - 0.5), 0, m).astype(np.int64)
    counts = np.zeros((m * m, m + 1), np.int32)
    np.add.at(counts, (column, first_above), 1)
    inside = np.cumsum(counts[:, :m], axis=1) % 2 == 1  # [column, z]
    return inside.reshape(m, m, m).transpose(2, 0, 1).ravel()  # [z, y, x]


col_ms = median_ms(columns)
col = columns()
print(f"open3d list_intersections, columns:  {col_ms:7.2f} ms; {col.sum()} voxels vs volgrasp {ours_grid.sum()}, {np.count_nonzero(col != ours_grid)} differ")
