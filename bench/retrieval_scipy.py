"""scipy's cKDTree on the clouds `cargo bench -p volgrasp-affordance` wrote: one 2048-point
query against 500 knowledge-base objects, the same Chamfer sum (eq. 6), no alignment.

    bench/.venv/bin/pip install scipy numpy
    cargo bench -p volgrasp-affordance && bench/.venv/bin/python bench/retrieval_scipy.py
"""
import pathlib, time

import numpy as np
from scipy.spatial import cKDTree

d = pathlib.Path(__file__).resolve().parent.parent / "target" / "bench-retrieval"
query = np.fromfile(d / "query.f64", dtype="<f8").reshape(-1, 3)
kb = np.fromfile(d / "kb.f64", dtype="<f8").reshape(500, -1, 3)

t = time.perf_counter()
trees = [cKDTree(c) for c in kb]
query_tree = cKDTree(query)
index_s = time.perf_counter() - t

t = time.perf_counter()
distances = [
    (tree.query(query)[0] ** 2).sum() + (query_tree.query(c)[0] ** 2).sum() for tree, c in zip(trees, kb)
]
full_s = time.perf_counter() - t
best = int(np.argmin(distances))
print(f"scipy cKDTree: indexing {index_s * 1e3:.1f} ms; all distances {full_s * 1e3:.1f} ms; best object {best}")
