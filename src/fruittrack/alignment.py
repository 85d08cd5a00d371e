"""Stable features and global registration of two sessions (Lobefaro et al. 2025, Sec. III-D).

*Stable features*: the reference map's points in a band along the world up axis (plant bases, pots, pipes), which
the paper assumes do not move between sessions; the odometry of the later session registers against them
(:meth:`fruittrack.odometry.Odometry.add_static_points`).

*Global registration* (optional; the paper assumes both sessions start at the same pose): FPFH features on a voxel
grid, mutual nearest neighbours in feature space, Open3D's RANSAC over those correspondences (seeded) and a
point-to-plane ICP refinement. The dominant plane (the floor) is found first (seeded RANSAC) and its points are
left out of the feature matching: they all look alike. The answer is refused with
:class:`~fruittrack.errors.AlignmentError` when it is not trustworthy:

* too few points (``min_points`` voxels per cloud);
* too little overlap (``min_fitness``), overall and *off the dominant plane*: a floor aligns whatever stands on
  it, so two unrelated patches of clutter reach a high fitness on the floor alone;
* too large residuals (``max_rmse_m``);
* too few feature matches agree with the result (``min_support``): a chance alignment of unrelated clouds keeps
  almost none of them, a true one many;
* an *ambiguous* scene (``max_ambiguity``): a RANSAC on the matches the chosen solution leaves unexplained, or a
  restart with another seed, finds a different transform that fits almost as well. Crop rows repeat every plant
  spacing, so this is the expected failure, not an exotic one.

Determinism: the voxel grid, normals, FPFH, the feature matching and the ICP are deterministic; Open3D's RANSAC is
deterministic for a given seed (``o3d.utility.random.seed``) and thread count (checked across processes).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .errors import AlignmentError
from .geometry import pose_difference

log = logging.getLogger(__name__)


def stable_mask(points_world: np.ndarray, up_axis: int = 2, min_m: float = 0.0, max_m: float = 1.2) -> np.ndarray:
    """Boolean mask of the points whose coordinate along ``up_axis`` lies in [min_m, max_m] (inclusive, as the
    authors' code's ``Threshold``)."""
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    if up_axis not in (0, 1, 2):
        raise AlignmentError(f"stable features: up_axis must be 0, 1 or 2, got {up_axis!r}")
    h = pts[:, up_axis]
    return (h >= min_m) & (h <= max_m)


def stable_points(points_world: np.ndarray, up_axis: int = 2, min_m: float = 0.0, max_m: float = 1.2) -> np.ndarray:
    """The stable-feature points of a reference map: those of :func:`stable_mask`."""
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    return pts[stable_mask(pts, up_axis, min_m, max_m)]


@dataclass
class GlobalRegistrationResult:
    T_target_from_source: np.ndarray  # (4,4)
    fitness: float  # fraction of the (voxelised) source points within 1.5 voxels of the target after refinement
    rmse_m: float  # RMS distance of those inliers
    ok: bool
    n_correspondences: int  # inlier point pairs after refinement
    ransac_fitness: float = 0.0
    ambiguity: float = 0.0  # fitness of the best alternative solution / fitness of the chosen one (0: none found)
    structure_fitness: float = 0.0  # fitness of the source points off the target's dominant plane (the floor)
    feature_support: int = 0  # FPFH matches that agree with the result (within 1.5 voxels)


# --------------------------------------------------------------------------------------------- helpers


def voxelize(points: np.ndarray, voxel: float) -> np.ndarray:
    """Centroid of the points of every occupied voxel, in voxel-key order (deterministic)."""
    from .geometry import voxel_keys

    keys = voxel_keys(points, voxel, by_reciprocal=True)  # floor(p * (1 / v)), as it always was
    order = np.argsort(keys, kind="stable")
    ks = keys[order]
    starts = np.flatnonzero(np.concatenate(([True], ks[1:] != ks[:-1])))
    sums = np.add.reduceat(points[order], starts, axis=0)
    counts = np.diff(np.append(starts, len(ks)))
    return sums / counts[:, None]


def _features(points: np.ndarray, voxel: float):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.0 * voxel, max_nn=30))
    # FPFH depends on the normals' signs: orient them consistently (towards the cloud's centroid)
    pcd.orient_normals_towards_camera_location(points.mean(axis=0))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5.0 * voxel, max_nn=100))
    return pcd, np.asarray(fpfh.data).T.copy(), np.asarray(pcd.normals).copy()


def _mutual_matches(fs: np.ndarray, ft: np.ndarray) -> np.ndarray:
    """(m,2) index pairs (source, target) that are each other's nearest neighbour in feature space."""
    _, s2t = cKDTree(ft).query(fs, k=1)
    _, t2s = cKDTree(fs).query(ft, k=1)
    src = np.flatnonzero(t2s[s2t] == np.arange(len(fs)))
    return np.stack([src, s2t[src]], axis=1).astype(np.int32)


def _ransac(src_pcd, tgt_pcd, corr: np.ndarray, dist: float, max_iterations: int, confidence: float,
            seed: int) -> np.ndarray | None:
    import open3d as o3d

    reg = o3d.pipelines.registration
    if len(corr) < 3:
        return None
    o3d.utility.random.seed(int(seed))
    res = reg.registration_ransac_based_on_correspondence(
        src_pcd, tgt_pcd, o3d.utility.Vector2iVector(corr), dist,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(dist)],
        reg.RANSACConvergenceCriteria(int(max_iterations), float(confidence)))
    if res.fitness <= 0:
        return None
    return np.asarray(res.transformation).copy()


def _refine(src: np.ndarray, tgt: np.ndarray, tgt_normals: np.ndarray, tree: cKDTree, T: np.ndarray,
            max_dist: float, iterations: int = 30) -> tuple[np.ndarray, float, float, int]:
    """Point-to-plane Gauss-Newton ICP (numpy, deterministic). Returns T, fitness, inlier RMSE, #inliers."""
    from .geometry import orthonormalize, so3_exp

    T = T.copy()
    for _ in range(iterations):
        P = src @ T[:3, :3].T + T[:3, 3]
        d, j = tree.query(P, k=1, distance_upper_bound=max_dist)
        ok = np.isfinite(d)
        if ok.sum() < 6:
            break
        p, q, n = P[ok], tgt[j[ok]], tgt_normals[j[ok]]
        c = q.mean(axis=0)
        r = np.einsum("ij,ij->i", n, p - q)
        J = np.hstack([n, np.cross(p - c, n)])
        A = J.T @ J + 1e-9 * np.eye(6)
        dx = np.linalg.solve(A, -J.T @ r)
        R = so3_exp(dx[3:])
        step = np.eye(4)
        step[:3, :3] = R
        step[:3, 3] = c + dx[:3] - R @ c
        T = orthonormalize(step @ T)
        if np.linalg.norm(dx) < 1e-7:
            break
    P = src @ T[:3, :3].T + T[:3, 3]
    d, _ = tree.query(P, k=1, distance_upper_bound=max_dist)
    ok = np.isfinite(d)
    n_in = int(ok.sum())
    rmse = float(np.sqrt(np.mean(d[ok] ** 2))) if n_in else float("inf")
    return T, n_in / max(len(src), 1), rmse, n_in


def dominant_plane(points: np.ndarray, dist: float, seed: int, iterations: int = 300,
                    min_fraction: float = 0.2) -> np.ndarray | None:
    """(n, d) of the plane n.x = d holding most points (seeded numpy RANSAC), or None below ``min_fraction``."""
    if len(points) < 3:
        return None
    rng = np.random.default_rng(seed)
    sample = points if len(points) <= 20000 else points[rng.choice(len(points), 20000, replace=False)]
    idx = rng.integers(0, len(sample), size=(iterations, 3))
    a, b, c = sample[idx[:, 0]], sample[idx[:, 1]], sample[idx[:, 2]]
    n = np.cross(b - a, c - a)
    length = np.linalg.norm(n, axis=1)
    good = length > 1e-9
    n, a = n[good] / length[good, None], a[good]
    d = np.einsum("ij,ij->i", n, a)
    best, best_count = None, 0
    for k in range(0, len(n), 50):
        counts = (np.abs(sample @ n[k:k + 50].T - d[k:k + 50]) < dist).sum(axis=0)
        j = int(np.argmax(counts))
        if counts[j] > best_count:
            best, best_count = (n[k + j], d[k + j]), int(counts[j])
    if best is None or best_count < min_fraction * len(sample):
        return None
    return np.append(best[0], best[1])


# --------------------------------------------------------------------------------------------- registration


def _finite_voxels(points: np.ndarray, v: float) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(axis=1)]
    return voxelize(pts, v) if len(pts) else pts


def _off_plane(points: np.ndarray, plane: np.ndarray | None, dist: float) -> np.ndarray:
    """Indices of the points at least ``dist`` from ``plane`` (all of them without a plane)."""
    if plane is None:
        return np.arange(len(points))
    return np.flatnonzero(np.abs(points @ plane[:3] - plane[3]) >= dist)


def _feature_matches(src: np.ndarray, tgt: np.ndarray, fs: np.ndarray, ft: np.ndarray,
                     src_plane: np.ndarray | None, tgt_plane: np.ndarray | None, dist: float) -> np.ndarray:
    """(m,2) mutual FPFH matches (source, target) among the points off each cloud's dominant plane (the floor has
    the same features everywhere); among all points when too few are left."""
    src_sel, tgt_sel = _off_plane(src, src_plane, 2 * dist), _off_plane(tgt, tgt_plane, 2 * dist)
    if len(src_sel) < 3 or len(tgt_sel) < 3:
        src_sel, tgt_sel = np.arange(len(src)), np.arange(len(tgt))
    corr = _mutual_matches(fs[src_sel], ft[tgt_sel])
    return np.stack([src_sel[corr[:, 0]], tgt_sel[corr[:, 1]]], axis=1).astype(np.int32)


def _resolve_alternatives(src, tgt, tgt_n, tree, corr, src_pcd, tgt_pcd, T, fit, rmse, n_in, v, dist,
                          max_iterations, confidence, seed, restarts):
    """Alternative solutions, from a RANSAC on the matches the chosen one does not explain and from ``restarts``
    RANSACs with other seeds: a better one replaces the chosen one; the best fit of one far from the chosen transform
    (3 voxels or 3 degrees), relative to the chosen fit, is the ambiguity (the data do not determine the answer: a
    repetitive row, unrelated clouds, too little structure). Returns T, fit, rmse, n_in, ambiguity."""
    P = src[corr[:, 0]] @ T[:3, :3].T + T[:3, 3]
    unexplained = np.linalg.norm(P - tgt[corr[:, 1]], axis=1) > 3.0 * v
    alternatives = []
    if unexplained.sum() >= 3:
        alternatives.append(_ransac(src_pcd, tgt_pcd, corr[unexplained], dist, max_iterations, confidence, seed + 1))
    for k in range(restarts):
        alternatives.append(_ransac(src_pcd, tgt_pcd, corr, dist, max_iterations, confidence, seed + 2 + k))
    ambiguity = 0.0
    for T2 in alternatives:
        if T2 is None:
            continue
        T2, fit2, _, _ = _refine(src, tgt, tgt_n, tree, T2, dist)
        dt, dr = pose_difference(T, T2)
        if fit2 > fit and (dt > 3.0 * v or dr > 3.0):  # a better one: keep it, judge the old one as alternative
            T, fit2, fit = T2, fit, fit2
            _, _, rmse, n_in = _refine(src, tgt, tgt_n, tree, T, dist, iterations=0)
        if (dt > 3.0 * v or dr > 3.0) and fit > 0:
            ambiguity = max(ambiguity, fit2 / fit)
    return T, fit, rmse, n_in, ambiguity


def _structure_fitness(src: np.ndarray, tgt: np.ndarray, T: np.ndarray, plane: np.ndarray | None, fit: float,
                       dist: float) -> float:
    """The fitness of the source points off the target's dominant plane (the floor aligns whatever stands on it);
    ``fit`` without a plane."""
    if plane is None:
        return fit
    P = src @ T[:3, :3].T + T[:3, 3]
    off_src = np.abs(P @ plane[:3] - plane[3]) >= dist
    off_tgt = np.abs(tgt @ plane[:3] - plane[3]) >= dist
    if off_src.sum() >= 3 and off_tgt.sum() >= 3:
        d_off, _ = cKDTree(tgt[off_tgt]).query(P[off_src], k=1, distance_upper_bound=dist)
        return float(np.isfinite(d_off).mean())
    return 0.0


def _check_trust(res: GlobalRegistrationResult, n_matches: int, dist: float, min_support: int, min_fitness: float,
                 max_rmse_m: float, max_ambiguity: float) -> None:
    """Raise :class:`AlignmentError` when the result is not trustworthy (the module docstring's list)."""
    support, fit, structure_fit, rmse, ambiguity = (res.feature_support, res.fitness, res.structure_fitness,
                                                     res.rmse_m, res.ambiguity)
    if support < min_support:
        raise AlignmentError(f"global registration refused: only {support} of {n_matches} feature matches agree "
                             f"with the result (need {min_support}): the clouds do not seem to show the same place")
    if fit < min_fitness:
        raise AlignmentError(f"global registration refused: fitness {fit:.3f} below {min_fitness} (only "
                             f"{100 * fit:.0f}% of the source lies within {dist:.3f} m of the target): too little "
                             "overlap, or the clouds show different places")
    if structure_fit < min_fitness:
        raise AlignmentError(f"global registration refused: off the dominant plane (the floor) only "
                             f"{100 * structure_fit:.0f}% of the source lies within {dist:.3f} m of the target "
                             f"(need {100 * min_fitness:.0f}%): the plane fits, what stands on it does not; the clouds "
                             "seem to show different places")
    if rmse > max_rmse_m:
        raise AlignmentError(f"global registration refused: inlier RMSE {rmse:.4f} m above {max_rmse_m} m")
    if ambiguity >= max_ambiguity:
        raise AlignmentError(f"global registration refused: ambiguous, an alternative transform fits "
                             f"{100 * ambiguity:.0f}% as well (a repetitive scene, e.g. one plant spacing along the "
                             "row, or unrelated clouds); keep the same-start assumption or map more frames")


def global_register(source_points: np.ndarray, target_points: np.ndarray, voxel_size_m: float = 0.02,
                    max_iterations: int = 100000, confidence: float = 0.999, min_fitness: float = 0.3,
                    max_rmse_m: float = 0.02, seed: int = 0, *, max_ambiguity: float = 0.8,
                    min_points: int = 500, restarts: int = 2, min_support: int = 6) -> GlobalRegistrationResult:
    """Register ``source_points`` (N,3) to ``target_points`` (M,3) without an initial guess.

    Returns ``T_target_from_source`` with the refined fitness and inlier RMSE; raises
    :class:`~fruittrack.errors.AlignmentError` when the result is not trustworthy (see the module docstring).
    ``max_ambiguity``: refuse when an alternative solution (at least 3 voxels or 3 degrees away; from a RANSAC on
    the matches the chosen solution leaves unexplained, and from ``restarts`` RANSACs with other seeds) reaches this
    fraction of the chosen solution's fitness. ``min_points``: voxels needed in each cloud. ``min_support``: FPFH
    matches that must agree with the result (a true alignment of the same place has many; a chance alignment of
    unrelated clouds almost none).

    Steps: voxelise -> FPFH features -> mutual matches off the dominant plane -> RANSAC -> ICP refinement ->
    alternatives (ambiguity) -> overlap off the plane and feature support -> checks.
    """
    if not (np.isfinite(voxel_size_m) and voxel_size_m > 0):
        raise AlignmentError(f"global registration: voxel size must be positive, got {voxel_size_m!r}")
    v = float(voxel_size_m)
    src, tgt = _finite_voxels(source_points, v), _finite_voxels(target_points, v)
    if len(src) < min_points or len(tgt) < min_points:
        raise AlignmentError(f"global registration: too few points after {v:.3f} m voxels (source {len(src)}, "
                             f"target {len(tgt)}; need {min_points} each): not enough overlap to align the sessions")
    dist = 1.5 * v
    src_pcd, fs, _ = _features(src, v)
    tgt_pcd, ft, tgt_n = _features(tgt, v)
    src_plane, tgt_plane = dominant_plane(src, dist, seed), dominant_plane(tgt, dist, seed)
    corr = _feature_matches(src, tgt, fs, ft, src_plane, tgt_plane, dist)
    T1 = _ransac(src_pcd, tgt_pcd, corr, dist, max_iterations, confidence, seed)
    if T1 is None:
        raise AlignmentError(f"global registration: RANSAC found no consistent transform among {len(corr)} "
                             "feature matches: the point clouds do not seem to show the same place")
    tree = cKDTree(tgt)
    ransac_fit = _refine(src, tgt, tgt_n, tree, T1, dist, iterations=0)[1]
    T, fit, rmse, n_in = _refine(src, tgt, tgt_n, tree, T1, dist)
    T, fit, rmse, n_in, ambiguity = _resolve_alternatives(src, tgt, tgt_n, tree, corr, src_pcd, tgt_pcd, T, fit,
                                                          rmse, n_in, v, dist, max_iterations, confidence, seed,
                                                          restarts)
    structure_fit = _structure_fitness(src, tgt, T, tgt_plane, fit, dist)
    P = src[corr[:, 0]] @ T[:3, :3].T + T[:3, 3]
    support = int((np.linalg.norm(P - tgt[corr[:, 1]], axis=1) < dist).sum())
    res = GlobalRegistrationResult(T, fit, rmse, True, n_in, ransac_fit, ambiguity, structure_fit, support)
    log.info("global registration: fitness %.3f (off the dominant plane %.3f, RANSAC %.3f), RMSE %.4f m, "
             "%d inliers, ambiguity %.2f, %d of %d feature matches agree", fit, structure_fit, ransac_fit, rmse, n_in,
             ambiguity, support, len(corr))
    _check_trust(res, len(corr), dist, min_support, min_fitness, max_rmse_m, max_ambiguity)
    return res
