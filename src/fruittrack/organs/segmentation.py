"""Spatial segmentation of a plant point cloud into organs (Paffenholz & Harmening 2014, Sec. 4.1).

1. Voxel grid (the graph's nodes; labels go back to every input point), normals by PCA in a radius.
2. Felzenszwalb-Huttenlocher (2004) on the radius graph: edge weight = angle between the normals (Eq. 4; the sign
   of a PCA normal is arbitrary, so the angle between the lines, arccos |n_i . n_j|), boundary evidence Eq. (1-3)
   with tau(C) = k / |C|, k small enough to over-segment.
3. Region merging (the paper's "statistical hypothesis test", Harmening 2013, not published): adjacent segments
   are joined, best pair first, while one quadric height field over their union fits nearly as well as the two
   separate fits (variance ratio test, :func:`merge_regions`).
4. Error class (label 0): segments lying mostly in the ground band (soil, pot, floor), and segments that are too
   small, too long (floor, walls, pipes) or too thin (stems, petioles) to be a leaf.
"""

from __future__ import annotations

import heapq
import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SegmentationParams:
    voxel_size_m: float
    normal_radius_m: float
    graph_radius_m: float
    fh_k: float
    merge_max_variance_ratio: float
    merge_min_contact_edges: int
    min_organ_points: int
    max_organ_length_m: float
    min_width_ratio: float
    ground_height_m: float | None
    ground_margin_m: float
    up_axis: int

    @staticmethod
    def from_config(c) -> "SegmentationParams":
        return SegmentationParams(c.voxel_size_m, c.normal_radius_m, c.graph_radius_m, c.fh_k,
                                  c.merge_max_variance_ratio, c.merge_min_contact_edges, c.min_organ_points,
                                  c.max_organ_length_m, c.min_width_ratio, c.ground_height_m, c.ground_margin_m,
                                  c.up_axis)


@dataclass
class Segmentation:
    labels: np.ndarray  # (N,) per input point: 0 = error class, 1.. segments (not yet temporal organ ids)
    voxel_points: np.ndarray  # (V,3) voxel centroids
    voxel_labels: np.ndarray  # (V,)
    voxel_of_point: np.ndarray  # (N,) index into voxel_points
    voxel_normals: np.ndarray  # (V,3)
    adjacency: dict  # (a, b) a < b -> contact edges between final segments
    n_fh_segments: int
    n_merged_segments: int
    seconds: dict


def voxelize(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Centroid per occupied voxel (V,3) and each point's voxel index (N,); voxels in lexicographic key order."""
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse, points)
    return sums / counts[:, None], inverse.reshape(-1)


def estimate_normals(points: np.ndarray, radius: float, max_nn: int = 30) -> np.ndarray:
    """Unit normals by PCA of the neighbours within ``radius`` (Open3D); sign arbitrary."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=max_nn))
    return np.asarray(pcd.normals).copy()


def radius_graph(points: np.ndarray, radius: float) -> np.ndarray:
    """(E,2) int pairs i < j closer than ``radius``, sorted (deterministic)."""
    from scipy.spatial import cKDTree

    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray").astype(np.int64)
    if len(pairs):
        pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    return pairs


def normal_angle_weights(normals: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Eq. (4) with unsigned normals: the angle (rad) between the normal lines of the edge's two nodes."""
    dots = np.abs(np.einsum("ij,ij->i", normals[edges[:, 0]], normals[edges[:, 1]]))
    return np.arccos(np.clip(dots, 0.0, 1.0))


def felzenszwalb(n: int, edges: np.ndarray, weights: np.ndarray, k: float) -> np.ndarray:
    """Felzenszwalb & Huttenlocher (2004) graph segmentation; returns a component index per node (0..C-1).

    Edges are visited by ascending weight; two components merge when the edge's weight is at most
    min(Int(C1) + k/|C1|, Int(C2) + k/|C2|) (Eq. 3), where Int(C) is the largest MST edge in C (Eq. 1) - with
    sorted edges, the weight of the edge that last merged C.
    """
    order = np.argsort(weights, kind="stable")
    ea = edges[order, 0].tolist()
    eb = edges[order, 1].tolist()
    ew = weights[order].tolist()
    parent = list(range(n))
    size = [1] * n
    thresh = [float(k)] * n  # Int(C) + k / |C|
    for a, b, w in zip(ea, eb, ew):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        while parent[b] != b:
            parent[b] = parent[parent[b]]
            b = parent[b]
        if a == b or w > thresh[a] or w > thresh[b]:
            continue
        if size[a] < size[b]:
            a, b = b, a
        parent[b] = a
        size[a] += size[b]
        thresh[a] = w + k / size[a]
    roots = np.array(parent)
    # final compression (vectorised)
    while True:
        nxt = roots[roots]
        if np.array_equal(nxt, roots):
            break
        roots = nxt
    _, comp = np.unique(roots, return_inverse=True)
    return comp.reshape(-1)


def group_indices(labels: np.ndarray) -> dict:
    """label -> indices of its elements (ascending), in one sort instead of one scan per label."""
    order = np.argsort(labels, kind="stable")
    lab = labels[order]
    cuts = np.flatnonzero(np.diff(lab)) + 1
    return {int(g[0]): ix for g, ix in zip(np.split(lab, cuts), np.split(order, cuts))} if len(lab) else {}


def _contacts(labels: np.ndarray, edges: np.ndarray) -> dict:
    la, lb = labels[edges[:, 0]], labels[edges[:, 1]]
    sel = la != lb
    a, b = np.minimum(la[sel], lb[sel]), np.maximum(la[sel], lb[sel])
    if not len(a):
        return {}
    key = a.astype(np.int64) * (int(labels.max()) + 1) + b
    uk, cnt = np.unique(key, return_counts=True)
    m = int(labels.max()) + 1
    return {(int(x // m), int(x % m)): int(c) for x, c in zip(uk, cnt)}


_MAX_FIT_POINTS = 1500


def quadric_fit(points: np.ndarray) -> tuple[float, int]:
    """Residual sum of squares and point count of w = quadric(u, v) in the PCA frame of ``points``."""
    n = len(points)
    if n > _MAX_FIT_POINTS:  # deterministic thinning: the fit only needs the shape
        points = points[np.linspace(0, n - 1, _MAX_FIT_POINTS).astype(int)]
        scale = n / len(points)
    else:
        scale = 1.0
    c = points.mean(axis=0)
    X = points - c
    if len(points) < 7:
        return 0.0, n
    _, _, Vt = np.linalg.svd(X, full_matrices=False)
    u, v, w = X @ Vt[0], X @ Vt[1], X @ Vt[2]
    A = np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], axis=1)
    coef, *_ = np.linalg.lstsq(A, w, rcond=None)
    r = w - A @ coef
    return float(r @ r) * scale, n


def merge_regions(points: np.ndarray, labels: np.ndarray, edges: np.ndarray, max_ratio: float,
                  min_contact: int) -> np.ndarray:
    """Join adjacent segments that describe one surface, most similar pair first.

    Test of a pair (a, b): s2_joint / max(s2_pooled, s2_noise) <= max_ratio, with s2_joint the residual variance of
    one quadric fitted to the union, s2_pooled = (RSS_a + RSS_b) / (n_a + n_b - 12) of the separate fits, and
    s2_noise the median residual variance of the segments with >= 50 points (the measurement noise, so that
    small segments, whose own fits are exact, are judged against the noise and not against zero). A union of two
    leaves meeting at an angle leaves residuals far above the noise; pieces of one bent leaf do not.
    """
    labels = labels.copy()
    idx_of = group_indices(labels)
    fits = {s: quadric_fit(points[ix]) for s, ix in idx_of.items()}
    big = [rss / max(n - 6, 1) for s, (rss, n) in fits.items() if n >= 50]
    s2_noise = float(np.median(big)) if big else 0.0
    contacts = _contacts(labels, edges)
    nbrs: dict = {s: {} for s in idx_of}
    for (a, b), c in contacts.items():
        nbrs[a][b] = c
        nbrs[b][a] = c
    version = {s: 0 for s in idx_of}

    def ratio(a: int, b: int) -> float:
        rss_j, n_j = quadric_fit(points[np.concatenate([idx_of[a], idx_of[b]])])
        pooled = (fits[a][0] + fits[b][0]) / max(n_j - 12, 1)
        return (rss_j / max(n_j - 6, 1)) / max(pooled, s2_noise, 1e-12)

    heap = [(ratio(a, b), a, b, 0, 0) for (a, b), c in contacts.items() if c >= min_contact]
    heapq.heapify(heap)
    # Lazy heap: a pair whose segments changed since it was scored is re-scored when it comes up, so a growing
    # segment (the floor) does not re-score all its neighbours after every merge.
    while heap:
        r, a, b, va, vb = heapq.heappop(heap)
        if r > max_ratio:
            break
        if a not in idx_of or b not in idx_of or nbrs[a].get(b, 0) < min_contact:
            continue
        if version[a] != va or version[b] != vb:
            r = ratio(a, b)
            if r <= max_ratio:
                heapq.heappush(heap, (r, a, b, version[a], version[b]))
            continue
        keep, gone = (a, b) if len(idx_of[a]) >= len(idx_of[b]) else (b, a)
        idx_of[keep] = np.concatenate([idx_of[keep], idx_of.pop(gone)])
        labels[idx_of[keep]] = keep
        fits[keep] = quadric_fit(points[idx_of[keep]])
        del fits[gone]
        version[keep] += 1
        for nb, c in nbrs.pop(gone).items():
            nbrs[nb].pop(gone, None)
            if nb == keep:
                continue
            known = nb in nbrs[keep]
            nbrs[keep][nb] = nbrs[keep].get(nb, 0) + c
            nbrs[nb][keep] = nbrs[keep][nb]
            if not known and nbrs[keep][nb] >= min_contact:
                heapq.heappush(heap, (r, min(keep, nb), max(keep, nb), -1, -1))  # scored when it comes up
        del version[gone]
    _, out = np.unique(labels, return_inverse=True)
    return out.reshape(-1)


def absorb_small(labels: np.ndarray, edges: np.ndarray, min_points: int) -> np.ndarray:
    """Segments below ``min_points`` join the neighbour they share most edges with (Felzenszwalb & Huttenlocher
    2004, Sec. 4.2 post-processing); isolated ones stay (the error class takes them)."""
    labels = labels.copy()
    for _ in range(3):
        sizes = np.bincount(labels)
        contacts = _contacts(labels, edges)
        best: dict = {}
        for (a, b), c in contacts.items():
            for s, o in ((a, b), (b, a)):
                if sizes[s] < min_points and sizes[o] >= sizes[s] and c > best.get(s, (0, -1))[0]:
                    best[s] = (c, o)
        if not best:
            break
        lut = np.arange(len(sizes))
        for s, (_, o) in best.items():
            lut[s] = o
        for _ in range(4):
            lut = lut[lut]
        labels = lut[labels]
    _, out = np.unique(labels, return_inverse=True)
    return out.reshape(-1)


def segment_shape(points: np.ndarray) -> tuple[float, float]:
    """Length and width of a segment: extents along its first two principal axes."""
    if len(points) < 3:
        return 0.0, 0.0
    X = points - points.mean(axis=0)
    _, _, Vt = np.linalg.svd(X[np.linspace(0, len(X) - 1, min(len(X), 5000)).astype(int)], full_matrices=False)
    u, v = X @ Vt[0], X @ Vt[1]
    return float(u.max() - u.min()), float(v.max() - v.min())


def segment(points: np.ndarray, p: SegmentationParams) -> Segmentation:
    """Segments (label per point, 0 = error class) of one epoch's registered cloud (N,3), metres."""
    import time

    t0 = time.perf_counter()
    n = len(points)
    ground = np.zeros(n, bool)
    if p.ground_height_m is not None:
        ground = points[:, p.up_axis] < p.ground_height_m + p.ground_margin_m
    vox, vox_of = voxelize(points, p.voxel_size_m)
    vox_ground = np.zeros(len(vox), bool)
    np.logical_or.at(vox_ground, vox_of, ground)
    # The ground band joins the graph: a leaf hanging over the pot's rim below the band stays whole, and the
    # segments lying mostly in the band (soil, pot, floor) go to the error class afterwards.
    pts = vox
    seconds = {"voxelize": time.perf_counter() - t0}
    t = time.perf_counter()
    normals = estimate_normals(pts, p.normal_radius_m) if len(pts) else np.zeros((0, 3))
    seconds["normals"] = time.perf_counter() - t
    t = time.perf_counter()
    edges = radius_graph(pts, p.graph_radius_m) if len(pts) else np.zeros((0, 2), np.int64)
    w = normal_angle_weights(normals, edges)
    seconds["graph"] = time.perf_counter() - t
    t = time.perf_counter()
    fh = felzenszwalb(len(pts), edges, w, p.fh_k) if len(pts) else np.zeros(0, np.int64)
    seconds["felzenszwalb"] = time.perf_counter() - t
    n_fh = int(fh.max()) + 1 if len(fh) else 0
    t = time.perf_counter()
    merged = merge_regions(pts, fh, edges, p.merge_max_variance_ratio, p.merge_min_contact_edges) if len(pts) \
        else fh
    merged = absorb_small(merged, edges, p.min_organ_points) if len(pts) else merged
    seconds["merge"] = time.perf_counter() - t
    # Error class.
    t = time.perf_counter()
    final = np.zeros(len(pts), np.int64)
    next_id = 1
    for s, ix in sorted(group_indices(merged).items()):
        if len(ix) < p.min_organ_points or vox_ground[ix].mean() >= 0.5:
            continue
        length, width = segment_shape(pts[ix])
        if length > p.max_organ_length_m or width < p.min_width_ratio * length:
            continue
        final[ix] = next_id
        next_id += 1
    vox_labels = final
    seconds["error_class"] = time.perf_counter() - t
    contacts = _contacts(vox_labels, edges)
    contacts = {k: v for k, v in contacts.items() if k[0] > 0}
    log.debug("segmentation: %d voxels, %d edges, %d FH segments, %d after merging, %d organs", len(pts),
              len(edges), n_fh, int(merged.max()) + 1 if len(merged) else 0, next_id - 1)
    return Segmentation(vox_labels[vox_of], vox, vox_labels, vox_of, normals, contacts, n_fh,
                        int(merged.max()) + 1 if len(merged) else 0, seconds)
