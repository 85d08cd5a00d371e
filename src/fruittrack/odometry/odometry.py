"""The odometry object: one :meth:`Odometry.register_frame` per frame (Lobefaro et al. 2025, Sec. III-A)."""

from __future__ import annotations

import logging
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError
from ..geometry import in_view, invert, orthonormalize, rotation_angle
from .correspondences import MapSearch
from .icp import IcpResult, ResidualModel, depth_noise_weights, icp
from .local_map import KEY_LIMIT, VoxelStore, voxel_downsample_indices
from .normals import estimate_normals
from .settings import FrameChecks, IcpSettings, MapSettings, ThresholdSettings, Tuning
from .threshold import AdaptiveThreshold

log = logging.getLogger(__package__)  # "fruittrack.odometry", the logger of the former single module


@dataclass
class RegistrationResult:
    """Outcome of one :meth:`Odometry.register_frame` call."""

    T_world_from_base: np.ndarray
    ok: bool
    iterations: int = 0
    fitness: float = 0.0  # fraction of the downsampled frame's points with an inlier correspondence
    rmse_m: float = 0.0  # RMS nearest-neighbour distance of the inlier correspondences
    correction_m: float = 0.0  # translation of the correction guess -> estimate
    correction_deg: float = 0.0
    n_points: int = 0  # points after downsampling
    n_registered: int = 0  # of those, the ICP source: the ones the previous frame had in view (OdometryView)
    n_correspondences: int = 0  # correspondences within 3 sigma at the last iteration
    sigma_m: float = 0.0  # adaptive threshold used for this frame
    degenerate_dims: int = 0  # directions the frame's geometry did not constrain (kept at the guess)
    constraint_ratio: float = float("nan")  # weakest over strongest constrained direction (icp.solve_constrained)
    message: str = ""
    T_guess: np.ndarray = field(default_factory=lambda: np.eye(4))
    source_idx: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=np.int64))  # into the input points
    accepted_idx: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=np.int64))  # integrated, into input


@dataclass(frozen=True)
class OdometryView:
    """What one frame of the camera sees: intrinsics ``K (3,3)``, image size in pixels, ``T_base_from_cam`` and the
    depth range of the points the odometry registers."""

    K: np.ndarray
    width: int
    height: int
    T_base_from_cam: np.ndarray
    depth_min_m: float
    depth_max_m: float


class Odometry:
    """Frame-to-local-map ICP with KISS-ICP's adaptive threshold, robust kernel and constant-velocity model.

    Poses are ``T_world_from_base``; the points given to :meth:`register_frame` are in the base frame. The first
    frame gets ``T_world_from_base_init`` (identity by default). The settings come from
    :func:`fruittrack.odometry.make_odometry`; ``seed`` draws the random point of each voxel
    (``Tuning.voxel_sample``); ``view`` (an :class:`OdometryView`) registers only the points the previous frame had
    in view (``odometry.seen_points_only``), all are integrated.
    """

    def __init__(self, map_settings: MapSettings, threshold: ThresholdSettings, icp_settings: IcpSettings,
                 checks: FrameChecks, tuning: Tuning, *, seed: int, T_world_from_base_init: np.ndarray | None = None,
                 view: OdometryView | None = None):
        self.map_settings, self.icp_settings, self.checks = map_settings, icp_settings, checks
        self.tuning = tuning = tuning.resolved(map_settings.voxel_size_m)
        self.view = view
        self._rng = np.random.default_rng(seed) if tuning.voxel_sample == "random" else None
        self.residual_model = ResidualModel(icp_settings.residual == "point_to_plane", tuning.kernel == "geman_mcclure",
                                            tuning.plane_regularization, icp_settings.min_eigen_ratio)
        self.inlier_radius_m = tuning.inlier_factor * map_settings.frame_voxel_size_m
        self._key_limit_m = 0.5 * KEY_LIMIT * min(map_settings.voxel_size_m, map_settings.frame_voxel_size_m,
                                                  tuning.map_frame_voxel_size_m)
        self.threshold = AdaptiveThreshold(threshold)
        self.local_map = VoxelStore(map_settings.voxel_size_m, map_settings.max_points_per_voxel)
        self.static_map = VoxelStore(map_settings.voxel_size_m, map_settings.max_points_per_voxel)
        T0 = np.eye(4) if T_world_from_base_init is None else np.asarray(T_world_from_base_init, dtype=np.float64)
        if T0.shape != (4, 4) or not np.isfinite(T0).all():
            raise ConfigError("T_world_from_base_init must be a finite 4x4 matrix")
        self.last_pose = orthonormalize(T0)
        self.last_delta = np.eye(4)
        self.poses: list[np.ndarray] = []
        self.T_world_from_keyframe: np.ndarray | None = None  # the last frame integrated into the local map
        self.n_failed = 0  # consecutive failed frames
        self.n_failed_total = 0
        self.stats = {"frames": 0, "main_rebuilds": 0, "static_rebuilds": 0, "queries": 0, "queried_points": 0,
                      "iterations": 0, "t_total": 0.0, "t_prepare": 0.0, "t_trees": 0.0, "t_icp": 0.0,
                      "t_query": 0.0, "t_integrate": 0.0, "t_normals": 0.0}
        self.search = MapSearch(self.local_map, self.static_map, map_settings.local_map_radius_m, tuning.knn,
                                tuning.rebuild_fraction, tuning.workers, self.stats)

    # ------------------------------------------------------------------ public API

    def predict_next_pose(self) -> np.ndarray:
        """The constant-velocity guess for the next frame (``last_pose @ last_delta``), before any ICP."""
        return orthonormalize(self.last_pose @ self.last_delta)

    def add_static_points(self, points_world: np.ndarray) -> int:
        """Add reference-map points (e.g. the stable features of Sec. III-D) that take part in registration.

        They live in their own voxel store (same voxel size and per-voxel cap), so they never take the place of the
        current session's points (the authors' code inserts them into the session's voxels, where they block
        current points), are never integrated into the session map, and are used only within
        ``local_map_radius_m`` of the current position. Returns the number of points kept.
        """
        pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        pts = pts[self._valid_idx(pts)]
        start = self.static_map.n
        acc = self.static_map.add(pts)
        if self.residual_model.point_to_plane and len(acc):
            allpts = self.static_map.points
            self.static_map.set_normals(start, estimate_normals(allpts, allpts[start:], self.tuning.normal_radius_m,
                                                                workers=self.tuning.workers))
        self.search.static_dirty = True
        return len(acc)

    def map_points(self) -> np.ndarray:
        """The current session's local-map points (world frame)."""
        return self.local_map.points[self.local_map.alive_mask()].copy()

    @property
    def sigma_m(self) -> float:
        return self.threshold.sigma

    def register_frame(self, points_base: np.ndarray, T_guess: np.ndarray | None = None,
                       depth_m: np.ndarray | None = None) -> RegistrationResult:
        """Estimate the pose of a frame (points ``(N,3)`` in the base frame), integrate it and return the result.

        Lobefaro et al. 2025, Sec. III-A, after KISS-ICP (Vizzo et al. 2023): downsample the frame, predict its pose
        (constant velocity, or ``T_guess``, e.g. a feature-based estimate), set the adaptive threshold, register it
        to the local map by robust ICP, check the result and integrate the frame. A failed frame keeps the guess
        and is not integrated. ``depth_m (N,)``: each point's depth along the optical axis, for the depth-noise
        weights of the residuals (``1 / sigma(z)^2`` relative to 1 m).
        """
        with self._timed("t_total"):
            self.stats["frames"] += 1
            with self._timed("t_prepare"):
                pts = np.asarray(points_base, dtype=np.float64).reshape(-1, 3)
                map_idx, src_idx = self._downsample(pts)  # 1. samples for the map and for the ICP
                guess = self._initial_guess(T_guess)  # 2. constant velocity or the caller's guess
                sigma = self.threshold.sigma  # 3. adaptive threshold
                frame = (pts[map_idx], map_idx)
                res = RegistrationResult(guess.copy(), ok=True, n_points=len(src_idx), n_registered=len(src_idx),
                                         sigma_m=sigma, T_guess=guess.copy(), source_idx=src_idx)
            if len(src_idx) < max(self.checks.min_points, 1):
                return self._fail(res, f"too few points ({len(src_idx)} after downsampling, need "
                                       f"{self.checks.min_points})")
            if not self.search.prepare(self.last_pose[:3, 3]):  # first frame: nothing to register against
                res.message = "empty map: pose set to the guess"
                return self._accept(res, frame, guess, guess)
            source, w_noise = self._icp_source(pts[src_idx], guess, depth_m, src_idx, res)
            with self._timed("t_icp"):  # 4. ICP
                try:
                    fit = icp(source, guess, self.search, 3.0 * sigma, self.tuning.kernel_factor * sigma,
                              self.residual_model, self.icp_settings.max_iterations,
                              self.icp_settings.convergence_eps, self.tuning.nn_tolerance_m, w_noise)
                except np.linalg.LinAlgError:
                    return self._fail(res, "degenerate ICP system (correspondences do not constrain the pose)", frame)
            self.stats["iterations"] += fit.iterations
            why = self._check(res, fit, guess, sigma)  # 5. divergence checks
            if why:
                return self._fail(res, why, frame)
            return self._accept(res, frame, guess, fit.T_world_from_base)  # 6. integrate, update threshold and motion

    # ------------------------------------------------------------------ the steps of register_frame

    def _downsample(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Indices of the frame's points that enter the map (``map_frame_voxel_size_m``, half a map voxel) and of
        the ICP source (``frame_voxel_size_m``): one point per voxel, drawn at random (seeded) or the first."""
        valid_idx = self._valid_idx(pts)
        if self._rng is not None:  # "first of a voxel" in a random order: a random point of each voxel
            valid_idx = valid_idx[self._rng.permutation(len(valid_idx))]
        map_idx = valid_idx[voxel_downsample_indices(pts[valid_idx], self.tuning.map_frame_voxel_size_m)]
        src_idx = map_idx[voxel_downsample_indices(pts[map_idx], self.map_settings.frame_voxel_size_m)]
        return map_idx, src_idx

    def _initial_guess(self, T_guess: np.ndarray | None) -> np.ndarray:
        if T_guess is None:
            return self.predict_next_pose()
        guess = np.asarray(T_guess, dtype=np.float64)
        if guess.shape != (4, 4) or not np.isfinite(guess).all():
            raise ConfigError("register_frame: T_guess must be a finite 4x4 matrix")
        return orthonormalize(guess)

    def _icp_source(self, source: np.ndarray, guess: np.ndarray, depth_m: np.ndarray | None, src_idx: np.ndarray,
                    res: RegistrationResult) -> tuple[np.ndarray, np.ndarray | None]:
        """The points the ICP registers (those the previous frame saw, with a view) and their depth-noise weights."""
        s = self.icp_settings
        w_noise = None if depth_m is None else depth_noise_weights(np.asarray(depth_m, np.float64)[src_idx],
                                                                   s.depth_noise_base_m, s.depth_noise_quadratic_per_m)
        seen = self._seen_before(source, guess)
        if seen is not None:
            source, w_noise = source[seen], None if w_noise is None else w_noise[seen]
            res.n_registered = len(source)
        return source, w_noise

    def _seen_before(self, source: np.ndarray, guess: np.ndarray) -> np.ndarray | None:
        """Mask of the source points (base frame, placed by ``guess``) that the last integrated frame had in view
        (the newest ground the local map holds), or None to register them all. The rest is new ground: its nearest
        map points lie on the map's border, behind, and would pull the estimate back along the motion (the faster
        the robot, the more of the frame that is). Only without a static map: a reference map also covers what this
        session has not seen yet."""
        if self.view is None or self.T_world_from_keyframe is None or self.search.has_static:
            return None
        v = self.view
        # that camera in this frame's base frame as the guess places it: one transform of the points
        T_base_from_prevcam = invert(guess) @ self.T_world_from_keyframe @ v.T_base_from_cam
        seen = in_view(source, T_base_from_prevcam, v.K, v.width, v.height, v.depth_min_m, v.depth_max_m)
        return seen if int(seen.sum()) >= max(self.checks.min_points, 1) and not seen.all() else None

    def _check(self, res: RegistrationResult, fit: IcpResult, guess: np.ndarray, sigma: float) -> str:
        """Fill in the fit's figures; the reason the frame failed, or "" (too few inliers, too large a correction)."""
        c, n = self.checks, res.n_registered
        res.iterations, res.n_correspondences = fit.iterations, fit.n_correspondences
        res.degenerate_dims, res.constraint_ratio = fit.degenerate_dims, fit.constraint_ratio
        inlier_r = min(3.0 * sigma, self.inlier_radius_m)
        dist = fit.distances_m
        inl = dist < inlier_r
        n_inl = int(inl.sum())
        res.fitness = n_inl / n
        res.rmse_m = float(np.sqrt(np.mean(dist[inl] ** 2))) if n_inl else 0.0
        dev = invert(guess) @ fit.T_world_from_base
        res.correction_m = float(np.linalg.norm(dev[:3, 3]))
        res.correction_deg = float(np.degrees(rotation_angle(dev[:3, :3])))
        res.T_world_from_base = fit.T_world_from_base
        need = max(c.min_points, int(np.ceil(c.min_fitness * n)))
        if n_inl < need:
            return (f"too few inlier correspondences ({n_inl} of {n} points within {inlier_r:.3f} m of the map; "
                    f"need {need})")
        if res.correction_m > c.max_correction_m or res.correction_deg > c.max_correction_deg:
            return (f"ICP correction of the guess too large ({res.correction_m:.3f} m, {res.correction_deg:.2f} deg; "
                    f"limits {c.max_correction_m} m, {c.max_correction_deg} deg)")
        return ""

    def _accept(self, res: RegistrationResult, frame, guess, T) -> RegistrationResult:
        self.threshold.update(invert(guess) @ T)
        if self._is_keyframe(T):
            self._integrate(res, frame, T)
        else:
            self._set_pose(T)
        self.n_failed = 0
        return res

    def _is_keyframe(self, T: np.ndarray) -> bool:
        """Whether a frame at ``T`` enters the local map: it moved ``keyframe_distance_m`` or turned
        ``keyframe_angle_deg`` from the last one that did (every frame at 0 and 0). Each integration writes the
        frame's pose error into the map the next frames register against: bounded per metre, not per frame."""
        if self.T_world_from_keyframe is None:
            return True
        m = self.map_settings
        d = invert(self.T_world_from_keyframe) @ T
        return bool(np.linalg.norm(d[:3, 3]) >= m.keyframe_distance_m
                    or np.degrees(rotation_angle(d[:3, :3])) >= m.keyframe_angle_deg)

    def _fail(self, res: RegistrationResult, why: str, frame: tuple | None = None) -> RegistrationResult:
        res.ok = False
        res.message = why
        log.warning("odometry frame %d: %s; keeping the guess", len(self.poses), why)
        res.T_world_from_base = res.T_guess.copy()
        self.n_failed += 1
        self.n_failed_total += 1
        reseed = self.n_failed >= self.tuning.max_consecutive_failures
        if frame is not None and (self.tuning.integrate_failed or reseed):
            if reseed and not self.tuning.integrate_failed:
                log.warning("odometry: %d failed frames in a row; integrating this one at its guess to re-seed the "
                            "local map", self.n_failed)
                res.message += "; integrated at the guess (re-seed)"
                self.n_failed = 0
            self._integrate(res, frame, res.T_guess)
        else:
            self._set_pose(res.T_guess)
        return res

    def _set_pose(self, T: np.ndarray) -> None:
        self.last_delta = orthonormalize(invert(self.last_pose) @ T)
        self.last_pose = T.copy()
        self.poses.append(T.copy())

    def _integrate(self, res: RegistrationResult, frame, T) -> None:
        """Add the frame at ``T`` to the local map (with normals for point-to-plane) and crop the map around T."""
        t0 = time.perf_counter()
        pts, idx = frame
        if len(pts):
            lm = self.local_map
            start = lm.n
            world = pts @ T[:3, :3].T + T[:3, 3]
            ok = np.flatnonzero((np.abs(world) < self._key_limit_m).all(axis=1))
            acc = ok[lm.add(world[ok])]
            res.accepted_idx = idx[acc]
            if self.residual_model.point_to_plane and len(acc):
                t1 = time.perf_counter()
                support = world[ok][voxel_downsample_indices(world[ok], self.tuning.normal_support_voxel_m)]
                lm.set_normals(start, estimate_normals(support, world[acc], self.tuning.normal_radius_m,
                                                       workers=self.tuning.workers))
                self.stats["t_normals"] += time.perf_counter() - t1
        self.local_map.crop(T[:3, 3], self.map_settings.local_map_radius_m)
        self.T_world_from_keyframe = T.copy()
        self._set_pose(T)
        self.stats["t_integrate"] += time.perf_counter() - t0

    def _valid_idx(self, pts: np.ndarray) -> np.ndarray:
        ok = np.isfinite(pts).all(axis=1) & (np.abs(pts) < self._key_limit_m).all(axis=1)
        return np.flatnonzero(ok)

    @contextmanager
    def _timed(self, key: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.stats[key] += time.perf_counter() - t0
