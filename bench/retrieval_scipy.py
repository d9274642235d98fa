"""scipy's cKDTree and pykdtree on the clouds `cargo bench -p volgrasp-affordance` wrote:
one 2048-point query against 500 knowledge-base objects, the same Chamfer sum (eq. 6),
without alignment and with the same PCA + four sign hypotheses + 10 ICP iterations on a
quarter of the points; on two threads both as scipy's `workers=2` (which splits each
query) and as a pool of two threads over the objects (what volgrasp does); and the exact
best match with an early stop like volgrasp's (a candidate dropped once a partial sum
exceeds the best so far).

    python3 -m venv bench/.venv
    bench/.venv/bin/pip install scipy==1.17.1 numpy==2.4.6 pykdtree==1.4.3
    cargo bench -p volgrasp-affordance && OMP_NUM_THREADS=1 bench/.venv/bin/python bench/retrieval_scipy.py

OMP_NUM_THREADS=1 keeps pykdtree (OpenMP inside each query) on one thread.
"""
import os, pathlib, time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy
from scipy.spatial import cKDTree

try:
    from pykdtree.kdtree import KDTree
except ImportError:  # the cKDTree figures stand alone
    KDTree = None
from importlib.metadata import version

print(f"numpy {np.__version__}, scipy {scipy.__version__}, pykdtree {version('pykdtree') if KDTree else 'absent'}")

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

# Two threads over the objects, one worker each: cKDTree releases the GIL while it queries.
with ThreadPoolExecutor(cores) as pool:
    distances, pool_s = fastest(
        lambda: list(pool.map(lambda tc: chamfer(tc[0], tc[1], 1), zip(trees, kb)))
    )
print(f"no alignment, all distances, a pool of {cores} threads over objects: {pool_s * 1e3:.1f} ms; best object {int(np.argmin(distances))}")

if KDTree is not None:
    (ptrees, pquery), pindex_s = fastest(lambda: ([KDTree(c) for c in kb], KDTree(query)))
    print(f"pykdtree: indexing 500 clouds: {pindex_s * 1e3:.1f} ms")

    def pchamfer(tree, cloud):
        return (tree.query(query, k=1)[0] ** 2).sum() + (pquery.query(cloud, k=1)[0] ** 2).sum()

    distances, p_s = fastest(lambda: [pchamfer(t, c) for t, c in zip(ptrees, kb)])
    print(f"pykdtree: no alignment, all distances, 1 thread: {p_s * 1e3:.1f} ms; best object {int(np.argmin(distances))}")


def best_early_stop():
    """The exact best match, each candidate's sum accumulated in blocks of 256 query
    points and dropped once it exceeds the best so far (the winner is unchanged)."""
    best, best_k = np.inf, -1
    for k, (tree, cloud) in enumerate(zip(trees, kb)):
        total = 0.0
        for start in range(0, len(query), 256):
            total += (tree.query(query[start:start + 256])[0] ** 2).sum()
            if total > best:
                break
        else:
            total += (query_tree.query(cloud)[0] ** 2).sum()
            if total < best:
                best, best_k = total, k
    return best_k


best_k, early_s = fastest(best_early_stop)
print(f"no alignment, exact best match with early stop, 1 worker: {early_s * 1e3:.1f} ms; best object {best_k}")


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
