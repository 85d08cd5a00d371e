"""Correspondences: the nearest map point of every source point, exact over the current map, cached across the
ICP's iterations.

:class:`MapSearch` keeps ``scipy.spatial.cKDTree`` snapshots of the local map: a big tree rebuilt only when the
points added since exceed ``rebuild_fraction`` of it, a small tree of those recent points rebuilt each frame, and
one of the static points (a reference map) near the current position. All are queried, so the search covers the
whole current map: no lag. Candidates that left the map (voxels dropped by the crop, static points beyond the
radius) are moved far away.

:class:`NearestNeighbours` caches, per source point, its ``k`` nearest candidates per tree and the bound ``D``
beyond which no other map point lies. A point keeps its nearest candidate while it has moved less than half the gap
to the next one (a cached candidate, or the bound); otherwise the cached candidates are re-ranked, and only points
that moved so far that the cache can no longer be trusted are queried again (well under 1 % of the points per
frame). With a tolerance of 0 the result equals a full nearest-neighbour search in every iteration (a test checks
it against brute force); a tolerance keeps a neighbour that is at most that much farther than the nearest, so that
near-ties do not flip back and forth between iterations.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.spatial import cKDTree

from .local_map import VoxelStore

FAR = 1.0e12  # sentinel coordinate of "no neighbour"


class SearchTree:
    """A cKDTree over a snapshot of points, with their normals alongside (one (n+1, 6) array, so a candidate costs one
    gather), padded with a far sentinel at index n (cKDTree's "missing" index)."""

    def __init__(self, pts: np.ndarray, normals: np.ndarray, serials: np.ndarray | None):
        self.n = len(pts)
        self.data = np.zeros((self.n + 1, 6))
        self.data[: self.n, :3] = pts
        self.data[: self.n, 3:] = normals
        self.data[self.n, :3] = FAR
        self.serials = None if serials is None else np.append(serials, -1)
        self.tree = cKDTree(pts, leafsize=16, balanced_tree=False, compact_nodes=False)

    @property
    def pts(self) -> np.ndarray:
        return self.data[:, :3]


class MapSearch:
    """The search trees over the session's local map and the static points, and their k-nearest candidates.

    ``stats`` (shared with the odometry) counts rebuilds, queries and query time."""

    def __init__(self, local_map: VoxelStore, static_map: VoxelStore, radius_m: float, knn: int,
                 rebuild_fraction: float, workers: int, stats: dict):
        self.local_map, self.static_map = local_map, static_map
        self.radius_m = radius_m
        self.knn, self.rebuild_fraction, self.workers = knn, rebuild_fraction, workers
        self.stats = stats
        self.main: SearchTree | None = None
        self.main_n = 0  # store points [0, main_n) are in the main tree
        self.recent: SearchTree | None = None
        self.recent_n = -1
        self.static: SearchTree | None = None
        self.static_center: np.ndarray | None = None
        self.static_dirty = False
        self.static_margin = 0.5 * radius_m
        self.center = np.zeros(3)  # the current position: static points within radius_m of it take part
        self.trees: list[SearchTree] = []

    @property
    def has_static(self) -> bool:
        return self.static is not None and self.static.n > 0

    def prepare(self, center: np.ndarray) -> list[SearchTree]:
        """Bring the trees up to date for a frame registered near ``center``; returns the non-empty ones."""
        t0 = time.perf_counter()
        self.center = center
        lm = self.local_map
        n_recent = lm.n - self.main_n
        if self.main is None or n_recent > self.rebuild_fraction * max(self.main.n, 1) \
                or lm.n_dead_points > self.rebuild_fraction * max(lm.n, 1):
            lm.compact()
            self.main = SearchTree(lm.points, lm.normals, lm.serials) if lm.n else None
            self.main_n = lm.n
            self.recent, self.recent_n = None, lm.n
            self.stats["main_rebuilds"] += 1
        elif lm.n != self.recent_n:
            m0 = self.main_n
            self.recent = SearchTree(lm.points[m0:], lm.normals[m0:], lm.serials[m0:]) if n_recent else None
            self.recent_n = lm.n
        if self.static_map.n:
            if self.static_dirty or self.static is None or \
                    np.linalg.norm(center - self.static_center) > self.static_margin:
                sm = self.static_map
                d = sm.points - center
                r = self.radius_m + self.static_margin
                sel = np.einsum("ij,ij->i", d, d) < r * r
                self.static = SearchTree(sm.points[sel], sm.normals[sel], None) if sel.any() else None
                self.static_center = center.copy()
                self.static_dirty = False
                self.stats["static_rebuilds"] += 1
        self.trees = [t for t in (self.main, self.recent, self.static) if t is not None and t.n > 0]
        self.stats["t_trees"] += time.perf_counter() - t0
        return self.trees

    def candidates(self, Q: np.ndarray, ub: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The k nearest map points of each query point ``Q (m,3)`` from every tree (points ``(m,K,3)``, normals
        ``(m,K,3)``) and the bound ``D (m,)``: every map point not among the candidates is at least D away from its
        query point. Candidates that are not part of the local map (dropped voxels, static points beyond the radius,
        cKDTree's "missing") are moved far away."""
        t0 = time.perf_counter()
        center = self.center
        r2 = self.radius_m ** 2
        parts = []
        D = np.full(len(Q), ub)
        for tr in self.trees:
            k = min(self.knn, tr.n)
            d, i = tr.tree.query(Q, k=k, distance_upper_bound=ub, workers=self.workers)
            if k == 1:
                d, i = d[:, None], i[:, None]
            if k == self.knn:  # else the tree returned all its points within ub: nothing of it is left beyond D = ub
                np.minimum(D, d[:, -1], out=D)
            c = tr.data[i]  # (m, k, 6): point and normal
            if tr.serials is None:  # static points: those within the radius of the current position
                e = c[:, :, :3] - center
                dead = np.einsum("ijk,ijk->ij", e, e) >= r2
            else:  # session points: those of voxels still in the local map
                dead = ~self.local_map.alive[tr.serials[i]]
            c[dead, :3] = FAR
            parts.append(c)
        self.stats["queries"] += 1
        self.stats["queried_points"] += len(Q)
        self.stats["t_query"] += time.perf_counter() - t0
        c = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)
        return c[:, :, :3], c[:, :, 3:], D


def nearest_and_gap(cand: np.ndarray, q: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest candidate of each query point and half the gap between the nearest and the next
    nearest map point (the second candidate or the bound D)."""
    diff = cand - q[:, None, :]
    d2 = np.einsum("ijk,ijk->ij", diff, diff)
    j = np.argmin(d2, axis=1)
    if d2.shape[1] > 1:
        two = np.sqrt(np.partition(d2, 1, axis=1)[:, :2])
        second = np.minimum(two[:, 1], D)
    else:
        two = np.sqrt(d2)
        second = D
    with np.errstate(invalid="ignore"):
        gap = 0.5 * (second - two[:, 0])
    gap[~np.isfinite(gap)] = -1.0
    return j, gap


class NearestNeighbours:
    """The nearest map point (and its normal) of every source point, kept up to date as the ICP moves the points.

    Points are relative to the linearisation centre ``c`` (the guess position); ``tau`` is the correspondence
    distance (queries reach ``2 tau``), ``tolerance_m`` how much farther than the nearest a kept neighbour may be.
    """

    def __init__(self, search: MapSearch, P: np.ndarray, c: np.ndarray, tau: float, tolerance_m: float):
        self.search, self.c, self.tau, self.tolerance_m = search, c, tau, tolerance_m
        self.ub = 2.0 * tau
        self.tol = 0.5 * tolerance_m
        self.cand, self.candn, self.D = search.candidates(P + c, self.ub)
        self.cand -= c
        self.q0 = P.copy()  # where each point's candidates were queried
        self.qref = P.copy()  # where its nearest candidate was last established
        j1, gap = nearest_and_gap(self.cand, self.q0, self.D)
        self.gap2 = self._gap2(gap)
        ar = np.arange(len(P))
        self.q1, self.n1 = self.cand[ar, j1], self.candn[ar, j1]  # the nearest candidate of every point, its normal

    def _gap2(self, gap: np.ndarray) -> np.ndarray:
        return np.where(gap >= 0, (gap + self.tol) ** 2, -1.0)

    def update(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The nearest map points ``(n,3)`` and their normals ``(n,3)`` of the points ``P (n,3)`` (relative to c).

        The nearest candidate found at ``qref`` stays the nearest map point while the point has moved from there by
        less than half the gap to the next one (cached or, beyond the bound, not); otherwise the cached candidates
        are re-ranked, and the trees are queried again when even the cached set can no longer be trusted (the point
        moved too far from where it was queried, ``q0``)."""
        cand, candn, D, q0 = self.cand, self.candn, self.D, self.q0
        mv = P - self.qref
        slow = np.flatnonzero(~(np.einsum("ij,ij->i", mv, mv) <= self.gap2))
        if len(slow):
            P_s = P[slow]
            diff = cand[slow] - P_s[:, None, :]
            d2 = np.einsum("ijk,ijk->ij", diff, diff)
            two = np.partition(d2, 1, axis=1)[:, :2] if d2.shape[1] > 1 else np.hstack([d2, d2 + np.inf])
            js = np.argmin(d2, axis=1)
            b1, b2 = np.sqrt(two[:, 0]), np.sqrt(two[:, 1])
            m0 = P_s - q0[slow]
            L = D[slow] - np.sqrt(np.einsum("ij,ij->i", m0, m0))  # no uncached map point is nearer than L
            need = (b1 > L) & (L < self.tau)
            with np.errstate(invalid="ignore"):
                g = 0.5 * (np.minimum(b2, L) - b1)
            g[need | ~np.isfinite(g)] = -1.0
            self.qref[slow] = P_s
            self.gap2[slow] = self._gap2(g)
            self.q1[slow], self.n1[slow] = cand[slow, js], candn[slow, js]
            if need.any():
                nd = slow[need]
                c2, n2, D2 = self.search.candidates(P[nd] + self.c, self.ub)
                c2 -= self.c
                cand[nd], candn[nd], D[nd], q0[nd], self.qref[nd] = c2, n2, D2, P[nd], P[nd]
                jn, gn = nearest_and_gap(c2, P[nd], D2)
                ar_n = np.arange(len(nd))
                self.gap2[nd] = self._gap2(gn)
                self.q1[nd], self.n1[nd] = c2[ar_n, jn], n2[ar_n, jn]
        return self.q1, self.n1
