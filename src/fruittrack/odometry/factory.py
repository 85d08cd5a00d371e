"""Config -> odometry: the depth range and voxel sizes the ICP works at, and the factories of the odometry and of
the feature-based guess."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..errors import ConfigError
from .features import FeatureMotion
from .odometry import Odometry, OdometryView
from .settings import FrameChecks, IcpSettings, MapSettings, ThresholdSettings, Tuning

if TYPE_CHECKING:  # pragma: no cover
    from ..config import Config


def icp_depth_range_m(cfg: "Config", gate_only: bool = False) -> tuple[float, float]:
    """Depth range (min, max) in metres of the points the odometry registers: the fruit gate's minimum, and the
    larger of the fruit gate's and ``odometry.depth_max_m``'s maximum; with ``gate_only`` the fruit gate alone (a
    reference map without points beyond it, see OdometryConfig)."""
    d, o = cfg.dataset, cfg.odometry
    max_range = d.depth_max_m if gate_only else max(d.depth_max_m, o.depth_max_m)
    if not np.isfinite(max_range) or max_range <= 0:
        raise ConfigError("dataset.depth_max_m / odometry.depth_max_m must be positive numbers for the ICP "
                          f"odometry, got {d.depth_max_m!r} / {o.depth_max_m!r}")
    return d.depth_min_m, max_range


def icp_voxel_sizes_m(cfg: "Config", gate_only: bool = False) -> tuple[float, float]:
    """(map voxel, frame voxel) in metres: ``odometry.voxel_size_m`` / ``frame_voxel_size_m``, or where unset the
    reference's rule ``voxel = depth_max / 100``, ``frame voxel = 1.5 voxel`` on :func:`icp_depth_range_m`."""
    o = cfg.odometry
    voxel = o.voxel_size_m if o.voxel_size_m is not None else icp_depth_range_m(cfg, gate_only)[1] / 100.0
    return voxel, o.frame_voxel_size_m if o.frame_voxel_size_m is not None else 1.5 * voxel


def make_odometry(cfg: "Config", T_init: np.ndarray | None = None, gate_only: bool = False, camera=None,
                  tuning: Tuning | None = None) -> Odometry:
    """The odometry of ``cfg.odometry`` over the depth range of :func:`icp_depth_range_m` with the voxel sizes of
    :func:`icp_voxel_sizes_m`; ``camera`` (a :class:`fruittrack.io.Camera`) for ``odometry.seen_points_only``;
    ``tuning`` replaces the implementation defaults of :class:`Tuning` (benchmarks, tests)."""
    o = cfg.odometry
    depth_min, max_range = icp_depth_range_m(cfg, gate_only)
    view = None
    if o.seen_points_only and camera is not None:
        view = OdometryView(np.asarray(camera.K, np.float64), int(camera.width), int(camera.height),
                            np.asarray(camera.T_base_from_cam, np.float64), depth_min, max_range)
    voxel, frame_voxel = icp_voxel_sizes_m(cfg, gate_only)
    weighted = o.depth_weighting
    return Odometry(
        MapSettings(voxel, frame_voxel, o.max_points_per_voxel, o.local_map_radius_m, o.keyframe_distance_m,
                    o.keyframe_angle_deg),
        ThresholdSettings(o.initial_threshold_m, o.min_motion_m, max_range),
        IcpSettings(o.residual, o.max_iterations, o.convergence_eps, o.min_eigen_ratio,
                    o.depth_noise_base_m if weighted else 0.0, o.depth_noise_quadratic_per_m if weighted else 0.0),
        FrameChecks(o.min_points, o.min_fitness, o.max_correction_m, o.max_correction_deg),
        Tuning() if tuning is None else tuning,
        seed=cfg.seed, T_world_from_base_init=T_init, view=view)


def make_feature_motion(cfg: "Config", camera) -> FeatureMotion | None:
    """The feature-based initial guess of ``cfg.odometry.initial_guess == "features"`` (else None) for a
    :class:`fruittrack.io.Camera`. Use: ``delta = fm.estimate(rgb, depth)``; ``guess = odo.last_pose @ delta`` if
    delta is not None else ``odo.predict_next_pose()``; ``odo.register_frame(points, T_guess=guess)``."""
    if cfg.odometry.initial_guess != "features":
        return None
    return FeatureMotion(camera.K, camera.T_base_from_cam, *icp_depth_range_m(cfg))
