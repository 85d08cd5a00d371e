"""Referencing of survey positions and epochs (Paffenholz & Harmening 2014, Sec. 3.2-3.3).

Within an epoch the positions start from their a-priori poses (coarse registration) and are refined pair-wise
against position 0 by Generalized ICP (Segal et al. 2009, plane-to-plane; Open3D), the plant being still during the
minute an epoch takes. Between epochs only the stable areas are used (the paper registers the plant's box; here: every point
below the ground band, i.e. soil, pot, floor), and each epoch is registered to epoch 0 (point-to-plane: the
stable areas are planes, pot walls and floor, seen alike in both epochs). Residuals are reported on
the stable areas (RMS of the nearest-neighbour distances within the ICP distance, and the share of stable points
that found a neighbour), before and after.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class IcpResult:
    T_target_from_source: np.ndarray
    fitness: float
    rmse_m: float
    fitness_before: float
    rmse_before_m: float


def _pcd(points: np.ndarray, voxel: float):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd = pcd.voxel_down_sample(voxel)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * voxel, max_nn=30))
    return pcd


def icp(source: np.ndarray, target: np.ndarray, max_distance_m: float, voxel_m: float, iterations: int,
        T_init: np.ndarray | None = None, method: str = "point_to_plane") -> IcpResult:
    """ICP of ``source`` onto ``target``: correspondences up to ``max_distance_m``, then a third of it.

    ``method``: "point_to_plane" (Chen & Medioni 1992) or "generalized" (Segal et al. 2009)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    src, tgt = _pcd(source, voxel_m), _pcd(target, voxel_m)
    T = np.eye(4) if T_init is None else T_init
    before = reg.evaluate_registration(src, tgt, max_distance_m, T)
    crit = reg.ICPConvergenceCriteria(max_iteration=iterations)
    for dist in (max_distance_m, max_distance_m / 3):
        if method == "generalized":
            T = reg.registration_generalized_icp(src, tgt, dist, T, reg.TransformationEstimationForGeneralizedICP(),
                                                 crit).transformation
        else:
            T = reg.registration_icp(src, tgt, dist, T, reg.TransformationEstimationPointToPlane(),
                                     crit).transformation
    after = reg.evaluate_registration(src, tgt, max_distance_m, T)
    return IcpResult(np.asarray(T).copy(), float(after.fitness), float(after.inlier_rmse), float(before.fitness),
                     float(before.inlier_rmse))


def register_positions(scans: list, max_distance_m: float, voxel_m: float, iterations: int
                       ) -> tuple[np.ndarray, list[np.ndarray], list[IcpResult]]:
    """Merge survey positions [(points_scanner, T_apriori)] into the epoch frame; ICP of each onto position 0.

    Returns the merged points (in the order of the scans), the refined poses and the ICP results.
    """
    p0, T0 = scans[0]
    target = p0 @ T0[:3, :3].T + T0[:3, 3]
    out, poses, results = [target], [T0], []
    for pts, T in scans[1:]:
        # Generalized ICP: two views of a plant overlap only in part and sample its thin leaves differently; a
        # plane-to-plane model of both clouds ignores where on a surface each scanner's points fall. On the
        # simulated plant (pose error at the plant): point-to-point 4-5 mm, point-to-plane 1-2 mm, GICP 0.2-0.4 mm.
        r = icp(pts, target, max_distance_m, voxel_m, iterations, T_init=T, method="generalized")
        if r.fitness < 0.2:
            log.warning("survey position registration is weak (fitness %.2f): check the a-priori poses",
                        r.fitness)
        poses.append(r.T_target_from_source)
        results.append(r)
        out.append(pts @ r.T_target_from_source[:3, :3].T + r.T_target_from_source[:3, 3])
    return np.concatenate(out), poses, results


def stable_mask(points: np.ndarray, ground_height_m: float | None, margin_m: float, up_axis: int) -> np.ndarray:
    if ground_height_m is None:
        return np.zeros(len(points), bool)
    return points[:, up_axis] < ground_height_m + margin_m
