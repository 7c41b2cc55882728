"""Minimum-cost assignment (the Hungarian method, O(n^2 m)) for the tracker's association of
tracks with detections: a few lines instead of importing scipy.optimize (about 0.5 s).
"""
from __future__ import annotations

import numpy as np

__all__ = ["assign"]


def assign(cost) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of a minimum-cost matching of a rectangular cost matrix.

    Every row is matched when rows <= columns (else every column), as
    ``scipy.optimize.linear_sum_assignment`` does; the caller gates pairs afterwards by
    their cost.

    Returns
    -------
    rows, cols : ndarray of int
        Matched pairs, rows ascending.
    """
    C = np.asarray(cost, dtype=float)
    if C.ndim != 2:
        raise ValueError(f"cost must be a 2-D matrix, got shape {C.shape}")
    if C.size == 0:
        return np.zeros(0, int), np.zeros(0, int)
    flip = C.shape[0] > C.shape[1]
    if flip:
        C = C.T
    n, m = C.shape
    # potentials u (rows), v (columns) and the matching p[col] = row, 1-based with 0 = dummy
    u = np.zeros(n + 1)
    v = np.zeros(m + 1)
    p = np.zeros(m + 1, dtype=int)
    way = np.zeros(m + 1, dtype=int)
    for i in range(1, n + 1):
        p[0] = i
        j0 = 0
        minv = np.full(m + 1, np.inf)
        used = np.zeros(m + 1, dtype=bool)
        while True:
            used[j0] = True
            i0 = p[j0]
            cur = C[i0 - 1] - u[i0] - v[1:]
            free = ~used[1:]
            better = free & (cur < minv[1:])
            minv[1:][better] = cur[better]
            way[1:][better] = j0
            cand = np.where(free, minv[1:], np.inf)
            j1 = int(np.argmin(cand)) + 1
            delta = cand[j1 - 1]
            u[p[used]] += delta
            v[used] -= delta
            minv[1:][free] -= delta
            j0 = j1
            if p[j0] == 0:
                break
        while j0:
            j1 = way[j0]
            p[j0] = p[j1]
            j0 = j1
    cols = np.flatnonzero(p[1:])
    rows = p[1:][cols] - 1
    if flip:
        rows, cols = cols, rows
    order = np.argsort(rows)
    return rows[order], cols[order]
