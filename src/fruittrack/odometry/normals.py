"""Surface normals of the local map's points (for the point-to-plane residual): PCA of a point's neighbours with the
smallest eigenvector in closed form."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def _smallest_eigenvectors(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form smallest eigenvalue and unit eigenvector of symmetric 3x3 matrices given by their 6 entries
    ``cov = (xx, xy, xz, yy, yz, zz)`` (each (n,)); a vectorised replacement for a batched ``eigh``."""
    xx, xy, xz, yy, yz, zz = cov
    m = (xx + yy + zz) / 3.0
    a, b, c = xx - m, yy - m, zz - m
    p = (a * a + b * b + c * c + 2.0 * (xy * xy + xz * xz + yz * yz)) / 6.0
    q = 0.5 * (a * (b * c - yz * yz) - xy * (xy * c - yz * xz) + xz * (xy * yz - b * xz))
    sp = np.sqrt(np.maximum(p, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(p > 1e-300, q / np.maximum(sp * sp * sp, 1e-300), 0.0)
    phi = np.arccos(np.clip(ratio, -1.0, 1.0)) / 3.0
    lam = m + 2.0 * sp * np.cos(phi + 2.0 * np.pi / 3.0)  # the smallest of the three
    r0 = np.stack([xx - lam, xy, xz], axis=1)
    r1 = np.stack([xy, yy - lam, yz], axis=1)
    r2 = np.stack([xz, yz, zz - lam], axis=1)
    cands = np.stack([np.cross(r0, r1), np.cross(r0, r2), np.cross(r1, r2)], axis=1)  # (n,3,3)
    nrm = np.einsum("ijk,ijk->ij", cands, cands)
    best = np.argmax(nrm, axis=1)
    ar = np.arange(len(lam))
    v = cands[ar, best]
    length = np.sqrt(nrm[ar, best])
    ok = length > 0
    v[ok] /= length[ok, None]
    v[~ok] = 0.0
    return lam, v


def estimate_normals(support: np.ndarray, query: np.ndarray, radius: float, k: int = 8, min_neighbours: int = 5,
                     max_curvature: float = 0.1, workers: int = 1) -> np.ndarray:
    """Unit normals (sign arbitrary) of ``query`` points from the PCA of their ``k`` nearest ``support`` points
    within ``radius``. Rows are zero where fewer than ``min_neighbours`` are found or the neighbourhood is not planar
    (the "surface variation", smallest eigenvalue over the trace, above ``max_curvature``): those points keep the
    point-to-point residual. The eigenvectors come in closed form (:func:`_smallest_eigenvectors`)."""
    m = len(query)
    out = np.zeros((m, 3))
    if m == 0 or len(support) < min_neighbours:
        return out
    k = min(k, len(support))
    d, i = cKDTree(support, balanced_tree=False, compact_nodes=False).query(
        query, k=k, distance_upper_bound=radius, workers=workers)
    if k == 1:
        return out
    valid = np.isfinite(d)
    cnt = valid.sum(axis=1)
    idx = np.flatnonzero(cnt >= min_neighbours)
    if not len(idx):
        return out
    v = valid[idx]
    c = cnt[idx].astype(np.float64)
    nb = np.vstack([support, np.zeros((1, 3))])[i[idx]] - query[idx, None, :]  # centred on the query (stable)
    nb[~v] = 0.0
    x, y, z = nb[:, :, 0], nb[:, :, 1], nb[:, :, 2]
    mx, my, mz = x.sum(1) / c, y.sum(1) / c, z.sum(1) / c
    cov = ((x * x).sum(1) / c - mx * mx, (x * y).sum(1) / c - mx * my, (x * z).sum(1) / c - mx * mz,
           (y * y).sum(1) / c - my * my, (y * z).sum(1) / c - my * mz, (z * z).sum(1) / c - mz * mz)
    lam, vec = _smallest_eigenvectors(cov)
    tr = cov[0] + cov[3] + cov[5]
    planar = (tr > 0) & (lam <= max_curvature * tr)
    out[idx[planar]] = vec[planar]
    return out
