"""Frame-to-local-map ICP odometry (Lobefaro et al. 2025, Sec. III-A), after KISS-ICP (Vizzo et al., RA-L 2023).

Per frame, :meth:`Odometry.register_frame` (``odometry.py``) reads like the paper:

1. downsample the frame: at ``map_frame_voxel_size_m`` (half a map voxel, KISS-ICP) for the map and at
   ``frame_voxel_size_m`` for the ICP source; one point of each voxel is kept, drawn at random (seeded), where the
   authors' code's ``VoxelDownSample`` keeps the first in pixel order (``local_map.py``);
2. initial guess from the constant-velocity model, ``last_pose @ last_delta`` (or ``T_guess``, e.g. from
   :class:`FeatureMotion`, ``features.py``);
3. KISS-ICP's adaptive threshold ``sigma``: correspondences up to ``3 sigma``, a Geman-McClure kernel of scale
   ``sigma`` (``threshold.py``);
4. Gauss-Newton ICP against the local voxel map and the static points of the two-session mode, at most
   ``max_iterations``, until ``|dx| < convergence_eps`` (``icp.py``; correspondences in ``correspondences.py``);
5. divergence checks: too few points, too few inlier correspondences (``min_fitness``), a correction of the guess
   beyond ``max_correction_*``, a degenerate system. A failed frame keeps the guess (the motion model carries on),
   is logged as a warning, returned with ``ok=False`` and is *not* integrated;
6. integrate the frame (``max_points_per_voxel`` per voxel, normals in ``normals.py``; voxels whose first point
   lies ``local_map_radius_m`` or more from the new position are dropped) and update the threshold and the motion
   model.

:func:`make_odometry` (``factory.py``) turns ``OdometryConfig`` into the typed settings of ``settings.py``.

Where this departs from KISS-ICP and the authors' code, and why (measured on the simulated glasshouse row, 150
frames at stride 8, noise on; drift = end-point error over 2 m travelled):

* Residual: point-to-plane by default (``residual``; point-to-point is one setting away). Point-to-point against a
  map sampled like the frame snaps the sampling grids together; drift 6.7 % of the distance, point-to-plane 0.3 %.
* Voxel sampling: a random point per voxel (``Tuning.voxel_sample``), not the first in pixel order. The first pixel
  of a voxel is always its top-left one, a choice fixed to the camera, and it biased the heading by about -0.002 deg
  per frame (on the 6 m simulated rows, drift 0.9-1.0 % -> 0.5-0.8 %). The draws come from a generator seeded by
  the config's ``seed``, so the poses stay the same from run to run.
* Threshold scale: the authors' ``initial_threshold 2.0 m`` / ``min_motion_th 0.01 m`` are LiDAR values. At
  ~1.3 cm per frame almost no model error exceeds 1 cm, so ``sigma`` stays near 2 m, every point of the frame is a
  correspondence and the kernel rejects nothing. Defaults here 0.05 m / 1 mm (the config says why).
* Kernel: dimensionally consistent Geman-McClure (``Tuning.kernel``); the authors' form has a scale of
  ``sqrt(sigma / 3)``.
* Rotations are re-orthonormalised after every product: without it the rigidity error of ``last_delta`` doubles each
  frame and the trajectory explodes after ~50 frames.

Speed (2 cores, numpy + scipy only):

* The local map is a voxel hash kept as numpy arrays (sorted voxel keys with counts, the points in an append
  buffer, voxels dropped by the radius crop marked dead by serial number and removed lazily). Nearest neighbours
  come from ``scipy.spatial.cKDTree`` snapshots, exact over the current map, and are cached across ICP iterations
  (``correspondences.py`` says how). The default tolerance, 0.2 map voxels (2 mm), keeps a neighbour that is at
  most that much farther than the nearest: near-ties no longer flip back and forth, which also stops Gauss-Newton
  from creeping (3.6 instead of 6.9 iterations per frame, 25 % less time, drift unchanged).
* The Gauss-Newton system comes from one (4n x 7) matrix product of stacked weighted Jacobian rows; normals from
  one KD-tree query per frame and closed-form 3x3 eigenvectors. Tree queries are independent per point and all
  reductions have a fixed order, so the same input gives the same poses bit for bit.
"""

from __future__ import annotations

from ..geometry import orthonormalize, rotation_angle, so3_exp
from .factory import icp_depth_range_m, icp_voxel_sizes_m, make_feature_motion, make_odometry
from .features import FeatureMotion
from .icp import IcpResult, ResidualModel, depth_noise_weights, gauss_newton_step, icp, solve_constrained
from .local_map import VoxelStore, voxel_downsample_indices
from .normals import estimate_normals
from .odometry import Odometry, OdometryView, RegistrationResult
from .settings import FrameChecks, IcpSettings, MapSettings, ThresholdSettings, Tuning
from .threshold import AdaptiveThreshold

__all__ = [
    "Odometry", "OdometryView", "RegistrationResult", "make_odometry", "make_feature_motion", "icp_depth_range_m",
    "icp_voxel_sizes_m", "MapSettings", "ThresholdSettings", "IcpSettings", "FrameChecks", "Tuning",
    "AdaptiveThreshold", "VoxelStore", "voxel_downsample_indices", "estimate_normals", "FeatureMotion", "icp",
    "IcpResult", "ResidualModel", "gauss_newton_step", "solve_constrained", "depth_noise_weights",
    # geometry, re-exported for callers of the former single module
    "so3_exp", "orthonormalize", "rotation_angle",
]
