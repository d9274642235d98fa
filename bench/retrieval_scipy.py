"""scipy's cKDTree on the clouds `cargo bench -p volgrasp-affordance` wrote: one 2048-point
query against 500 knowledge-base objects, the same Chamfer sum (eq. 6), without alignment
and with the same PCA + four sign hypotheses + 10 ICP iterations on every fourth point.

    bench/.venv/bin/pip install scipy numpy
    cargo bench -p volgrasp-affordance && bench/.venv/bin/python bench/retrieval_scipy.py
"""
import os, pathlib, time

import numpy as np
from scipy.spatial import cKDTree

d = pathlib.Path(__file__).resolve().parent.parent / "target" / "bench-retrieval"
query = np.fromfile(d / "query.f64", dtype="<f8").reshape(-1, 3)
kb = np.fromfile(d / "kb.f64", dtype="<f8").reshape(500, -1, 3)
cores = os.cpu_count()
REPEATS = 3  # the fastest of three runs, as the Rust bench


def fastest(f):
    best = None
    for _ in range(REPEATS):
        t = time.perf_counter()
        out = f()
        s = time.perf_counter() - t
        best = s if best is None else min(best, s)
    return out, best


(trees, query_tree), index_s = fastest(lambda: ([cKDTree(c) for c in kb], cKDTree(query)))
print(f"indexing 500 clouds: {index_s * 1e3:.1f} ms")


def chamfer(tree, cloud, workers):
    return (tree.query(query, workers=workers)[0] ** 2).sum() + (
        query_tree.query(cloud, workers=workers)[0] ** 2
    ).sum()


for workers in [1, cores]:
    distances, full_s = fastest(lambda: [chamfer(tree, c, workers) for tree, c in zip(trees, kb)])
    best = int(np.argmin(distances))
    print(f"no alignment, all distances, {workers} worker(s): {full_s * 1e3:.1f} ms; best object {best}")


def principal_axes(points):
    c = points.mean(0)
    w, v = np.linalg.eigh((points - c).T @ (points - c))
    v = v[:, ::-1].copy()
    if np.linalg.det(v) < 0:
        v[:, 2] *= -1
    return c, v


def kabsch(src, dst):
    cs, cd = src.mean(0), dst.mean(0)
    u, _, vt = np.linalg.svd((src - cs).T @ (dst - cd))
    s = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, s]) @ u.T
    return r, cd - r @ cs


def aligned(tree, cloud):
    """The best of four PCA sign hypotheses refined by ICP, as volgrasp's `align`: a
    hypothesis stops once its first direction's sum exceeds the best so far."""
    ca, ea = principal_axes(query)
    cb, eb = principal_axes(cloud)
    sparse = cloud[::4]
    best = np.inf
    for signs in ([1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]):
        r = ea @ np.diag(signs) @ eb.T
        t = ca - r @ cb
        for _ in range(10):
            _, idx = query_tree.query(sparse @ r.T + t)
            r, t = kabsch(sparse, query[idx])
        there = (tree.query((query - t) @ r)[0] ** 2).sum()
        if there > best:
            continue
        best = min(best, there + (query_tree.query(cloud @ r.T + t)[0] ** 2).sum())
    return best


distances, aligned_s = fastest(lambda: [aligned(tree, c) for tree, c in zip(trees, kb)])
print(f"PCA+ICP alignment, all distances, 1 worker: {aligned_s * 1e3:.1f} ms; best object {int(np.argmin(distances))}")
