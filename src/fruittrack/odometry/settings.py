"""The odometry's arguments as typed objects (:func:`fruittrack.odometry.make_odometry` builds them from
``OdometryConfig``, which holds every user-facing default; :class:`Tuning` holds the implementation choices that are
not configuration, and is their only default)."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from ..errors import ConfigError


def _coerce(obj) -> None:
    """Store the numbers of a frozen dataclass as the types its annotations name (a config may give 3 for 3.0)."""
    for f in fields(obj):
        v = getattr(obj, f.name)
        if f.type == "float":
            object.__setattr__(obj, f.name, float(v))
        elif f.type == "int":
            object.__setattr__(obj, f.name, int(v))


def _positive(section: str, obj, names: tuple[str, ...]) -> None:
    for name in names:
        value = getattr(obj, name)
        if not np.isfinite(value) or value <= 0:
            raise ConfigError(f"{section}.{name} must be a positive number, got {value!r}")


@dataclass(frozen=True)
class MapSettings:
    """The local map and the frame's downsampling: map voxel, ICP-source voxel, per-voxel cap, crop radius, and
    the motion after which a frame is integrated (keyframes; 0 and 0: every frame)."""

    voxel_size_m: float
    frame_voxel_size_m: float
    max_points_per_voxel: int
    local_map_radius_m: float
    keyframe_distance_m: float
    keyframe_angle_deg: float

    def __post_init__(self):
        _positive("odometry", self, ("voxel_size_m", "frame_voxel_size_m", "local_map_radius_m"))
        if self.max_points_per_voxel < 1:
            raise ConfigError("odometry.max_points_per_voxel and odometry.max_iterations must be at least 1")
        if self.keyframe_distance_m < 0 or self.keyframe_angle_deg < 0:
            raise ConfigError("odometry.keyframe_distance_m and keyframe_angle_deg: expected >= 0")
        _coerce(self)


@dataclass(frozen=True)
class ThresholdSettings:
    """KISS-ICP's adaptive threshold (:class:`fruittrack.odometry.threshold.AdaptiveThreshold`); ``max_range_m`` is
    the maximum depth of the points the ICP registers."""

    initial_threshold_m: float
    min_motion_m: float
    max_range_m: float

    def __post_init__(self):
        _positive("odometry", self, ("initial_threshold_m", "max_range_m"))
        if self.min_motion_m < 0:
            raise ConfigError("odometry.min_motion_m and min_points must be >= 0, min_fitness in [0, 1]")
        _coerce(self)


@dataclass(frozen=True)
class IcpSettings:
    """The Gauss-Newton ICP: residual, iteration limit and convergence, degeneracy ratio (Zhang et al. 2016) and the
    depth-noise model ``sigma(z) = base + quadratic z^2`` of the residual weights (both 0: no weighting)."""

    residual: str
    max_iterations: int
    convergence_eps: float
    min_eigen_ratio: float
    depth_noise_base_m: float
    depth_noise_quadratic_per_m: float

    def __post_init__(self):
        _positive("odometry", self, ("convergence_eps",))
        if self.max_iterations < 1:
            raise ConfigError("odometry.max_points_per_voxel and odometry.max_iterations must be at least 1")
        if self.residual not in ("point_to_point", "point_to_plane"):
            raise ConfigError(f"odometry.residual: expected point_to_point or point_to_plane, got {self.residual!r}")
        if not (self.depth_noise_base_m >= 0 and self.depth_noise_quadratic_per_m >= 0
                and 0 <= self.min_eigen_ratio < 1):
            raise ConfigError("odometry.depth_noise_* must be >= 0 and min_eigen_ratio in [0, 1)")
        _coerce(self)


@dataclass(frozen=True)
class FrameChecks:
    """When a frame counts as failed: too few points, too few inliers (``min_fitness``), too large a correction."""

    min_points: int
    min_fitness: float
    max_correction_m: float
    max_correction_deg: float

    def __post_init__(self):
        _positive("odometry", self, ("max_correction_m", "max_correction_deg"))
        if self.min_points < 0 or not 0 <= self.min_fitness <= 1:
            raise ConfigError("odometry.min_motion_m and min_points must be >= 0, min_fitness in [0, 1]")
        _coerce(self)


@dataclass(frozen=True)
class Tuning:
    """Implementation choices, not configuration (the package docstring says why each is what it is).

    * ``plane_regularization``: that times the point-to-point term is added to every point-to-plane residual
      (keeps single-plane views solvable).
    * ``normal_radius_m`` (None: 3 map voxels), ``normal_support_voxel_m`` (None: one map voxel): a map point's
      normal is the PCA of its frame's points within the radius, sampled at the support voxel.
    * ``kernel``: "geman_mcclure", weight ``(k^2 / (k^2 + e^2))^2`` with ``k = kernel_factor * sigma`` (as current
      KISS-ICP); "kiss" is KISS-ICP's and the authors' code's ``k^2 / (k + e^2)^2``, which mixes metres and square
      metres: its scale is ``sqrt(k)``, 18 cm for ``k`` = 3.3 cm, so at RGB-D scale it hardly down-weights anything.
    * ``inlier_factor``: a correspondence within ``inlier_factor * frame_voxel_size_m`` counts for ``fitness``.
    * ``integrate_failed``: integrate a failed frame at its guess anyway (default: not, its data are suspect, unless
      ``max_consecutive_failures`` frames in a row failed: then the map is re-seeded at the guess, or the odometry
      would stay lost once the camera has left the mapped area).
    * ``map_frame_voxel_size_m`` (None: half a map voxel, as KISS-ICP): the frame is downsampled at this size
      before it enters the map (the ICP source is ``frame_voxel_size_m``; the authors' code integrates that).
    * ``knn``, ``rebuild_fraction``, ``workers``: search-structure tuning (candidates per tree, when the big tree is
      rebuilt, cKDTree query threads; more threads did not pay on 2 shared cores).
    * ``nn_tolerance_m`` (None: 0.2 map voxels; 0 = exact): a correspondence may be this much farther than the
      exact nearest map point.
    * ``voxel_sample``: "random" (one point per voxel drawn with a generator seeded by the config's ``seed``) or
      "first" (the first point in input order, the authors' code).
    """

    plane_regularization: float = 0.001
    normal_radius_m: float | None = None
    normal_support_voxel_m: float | None = None
    kernel: str = "geman_mcclure"
    kernel_factor: float = 1.0
    inlier_factor: float = 3.0
    integrate_failed: bool = False
    map_frame_voxel_size_m: float | None = None
    knn: int = 5
    rebuild_fraction: float = 0.2
    workers: int = 1
    max_consecutive_failures: int = 5
    nn_tolerance_m: float | None = None
    voxel_sample: str = "random"

    def __post_init__(self):
        _positive("odometry", self, ("kernel_factor", "inlier_factor"))
        if self.knn < 1:
            raise ConfigError("odometry.max_points_per_voxel and odometry.max_iterations must be at least 1")
        if not self.plane_regularization >= 0:
            raise ConfigError("odometry.plane_regularization must be >= 0")
        if self.voxel_sample not in ("random", "first"):
            raise ConfigError(f"odometry voxel_sample: expected random or first, got {self.voxel_sample!r}")
        if self.kernel not in ("geman_mcclure", "kiss"):
            raise ConfigError(f"odometry kernel: expected geman_mcclure or kiss, got {self.kernel!r}")
        if self.map_frame_voxel_size_m is not None and not self.map_frame_voxel_size_m > 0:
            raise ConfigError("map_frame_voxel_size_m must be positive")

    def resolved(self, voxel_size_m: float) -> "Tuning":
        """This with every None replaced by its rule on the map voxel."""
        v = float(voxel_size_m)
        pick = lambda value, rule: rule if value is None else float(value)  # noqa: E731
        return replace(self, normal_radius_m=pick(self.normal_radius_m, 3.0 * v),
                       normal_support_voxel_m=pick(self.normal_support_voxel_m, v),
                       map_frame_voxel_size_m=pick(self.map_frame_voxel_size_m, 0.5 * v),
                       nn_tolerance_m=pick(self.nn_tolerance_m, 0.2 * v),
                       plane_regularization=float(self.plane_regularization), kernel_factor=float(self.kernel_factor),
                       inlier_factor=float(self.inlier_factor), knn=int(self.knn),
                       rebuild_fraction=float(self.rebuild_fraction), workers=int(self.workers),
                       max_consecutive_failures=max(1, int(self.max_consecutive_failures)),
                       integrate_failed=bool(self.integrate_failed))
