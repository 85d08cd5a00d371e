"""Frame-to-local-map point-to-point ICP odometry (seed 000 Sec. III-A), after KISS-ICP (Vizzo et al., RA-L 2023).

Per frame, :meth:`Odometry.register_frame` reads like the paper:

1. voxel-downsample the frame (``frame_voxel_size_m``, first point per voxel, as the reference's ``VoxelDownSample``);
2. initial guess from the constant-velocity model, ``last_pose @ last_delta`` (or an external guess);
3. KISS-ICP adaptive threshold ``sigma``: correspondences up to ``3 sigma``, Geman-McClure kernel ``sigma / 3`` (the
   reference's choice; current KISS-ICP uses ``sigma``);
4. point-to-point Gauss-Newton ICP against the local voxel map (and the static reference points of the two-session
   mode), at most ``max_iterations``, stop when ``|dx| < convergence_eps``;
5. divergence checks (too few points, too few inlier correspondences, correction from the guess beyond
   ``max_correction_*``); a failed frame keeps the guess, is logged and is *not* integrated;
6. integrate the frame into the local map (``max_points_per_voxel`` per voxel; voxels whose first point lies
   ``local_map_radius_m`` or more from the new position are dropped) and update threshold and motion model.

Implementation choices (measured on 2 cores, see benchmarks/bench_odometry.py):

* The local map is a voxel hash kept as numpy arrays (sorted voxel keys with counts, points in an append buffer).
  Nearest neighbours come from ``scipy.spatial.cKDTree`` snapshots of the map, not from a per-point voxel search
  (a 27-voxel search is not vectorisable in numpy at speed). Because the map changes slowly, the big snapshot tree is
  rebuilt only when the points added since its build exceed ``rebuild_fraction`` of it; the points added since then
  live in a second, small tree that is rebuilt each frame. Both trees are always queried, so the search is *exact*
  over the current map: no lag.
* Correspondences are cached across ICP iterations: each source point keeps its ``k`` nearest map candidates and
  the distance bound ``D`` beyond which no other map point lies (the k-th distance, or the query's upper bound).
  After the point moved by ``delta``, every other map point is at least ``D - delta`` away, so the nearest cached
  candidate is provably the exact nearest neighbour whenever it is closer than that; only the remaining points are
  queried again. After the first iterations nearly no point needs a new tree query, so an ICP iteration costs a few
  vectorised array operations. The result is identical to a full nearest-neighbour query in every iteration.
* The Gauss-Newton system is built from 16 column sums of a (n,16) array (a fixed-order numpy reduction) and
  solved with LAPACK, relative to the guess position (well conditioned far from the world origin). Tree queries are
  independent per point, so the whole registration is deterministic bit for bit.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from .errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    from .config import Config

log = logging.getLogger(__name__)

_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)
_KEY_LIMIT = _KEY_OFFSET - 2  # voxel index magnitude that still packs into 21 bits per axis
_FAR = 1.0e12  # sentinel coordinate of "no neighbour"


# --------------------------------------------------------------------------------------------- small helpers


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Integer voxel coordinates floor(p / voxel_size), packed into one int64 per point (21 bits per axis)."""
    g = np.floor(points * (1.0 / voxel_size)).astype(np.int64) + _KEY_OFFSET
    return (g[:, 0] << (2 * _KEY_BITS)) | (g[:, 1] << _KEY_BITS) | g[:, 2]


def voxel_downsample_indices(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """Indices (ascending) of the first point of every occupied voxel, in input order.

    The points must lie within +-2**20 voxels of the origin (see :func:`voxel_keys`).
    """
    n = len(points)
    if n == 0:
        return np.empty(0, dtype=np.int64)
    keys = voxel_keys(points, voxel_size)
    order = np.argsort(keys)  # introsort: deterministic for a given input; the first index is taken below
    ks = keys[order]
    starts = np.flatnonzero(np.concatenate(([True], ks[1:] != ks[:-1])))
    first = np.minimum.reduceat(order, starts)
    first.sort()
    return first


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula."""
    theta = float(np.sqrt(w @ w))
    K = _skew(w)
    if theta < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + (np.sin(theta) / theta) * K + ((1.0 - np.cos(theta)) / theta**2) * (K @ K)


def rotation_angle(R: np.ndarray) -> float:
    """Rotation angle in radians of a 3x3 rotation matrix."""
    return float(np.arccos(np.clip((np.trace(R[:3, :3]) - 1.0) * 0.5, -1.0, 1.0)))


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """T with its rotation projected onto SO(3) (SVD); keeps products of many poses rigid."""
    out = np.array(T, dtype=np.float64, copy=True)
    U, _, Vt = np.linalg.svd(out[:3, :3])
    if np.linalg.det(U @ Vt) < 0:
        U[:, -1] *= -1
    out[:3, :3] = U @ Vt
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def _inv(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


# --------------------------------------------------------------------------------------------- adaptive threshold


class AdaptiveThreshold:
    """KISS-ICP's adaptive correspondence threshold.

    ``sigma = sqrt(sse / n)`` with ``sse`` starting at ``initial_threshold**2`` and ``n`` at 1; every model deviation
    (correction of the prediction) whose error ``|t| + 2 max_range sin(theta / 2)`` exceeds ``min_motion`` adds its
    square to ``sse``.
    """

    def __init__(self, initial_threshold_m: float, min_motion_m: float, max_range_m: float):
        self.min_motion_m = float(min_motion_m)
        self.max_range_m = float(max_range_m)
        self.sse = float(initial_threshold_m) ** 2
        self.num_samples = 1

    def model_error(self, deviation: np.ndarray) -> float:
        theta = rotation_angle(deviation[:3, :3])
        return float(np.linalg.norm(deviation[:3, 3]) + 2.0 * self.max_range_m * np.sin(theta / 2.0))

    def update(self, deviation: np.ndarray) -> None:
        e = self.model_error(deviation)
        if e > self.min_motion_m:
            self.sse += e * e
            self.num_samples += 1

    @property
    def sigma(self) -> float:
        return float(np.sqrt(self.sse / self.num_samples))


# --------------------------------------------------------------------------------------------- voxel map


class VoxelStore:
    """A voxel hash of points as numpy arrays: at most ``max_points_per_voxel`` points per voxel, first come first
    kept. Voxels carry a serial number; a voxel dropped by :meth:`crop` is marked dead at once (O(voxels)) and its
    points leave the point buffer at the next :meth:`compact`."""

    def __init__(self, voxel_size_m: float, max_points_per_voxel: int):
        self.voxel_size = float(voxel_size_m)
        self.max_per_voxel = int(max_points_per_voxel)
        self._pts = np.empty((4096, 3))
        self._pserial = np.empty(4096, dtype=np.int64)
        self.n = 0
        self.vkeys = np.empty(0, dtype=np.int64)  # sorted
        self.vcount = np.empty(0, dtype=np.int64)
        self.vfirst = np.empty((0, 3))
        self.vserial = np.empty(0, dtype=np.int64)
        self.alive = np.zeros(1024, dtype=bool)  # by serial
        self.next_serial = 0
        self.n_dead_points = 0

    @property
    def points(self) -> np.ndarray:
        return self._pts[: self.n]

    @property
    def serials(self) -> np.ndarray:
        return self._pserial[: self.n]

    def alive_points(self) -> np.ndarray:
        return self.points[self.alive[self.serials]]

    @property
    def n_voxels(self) -> int:
        return len(self.vkeys)

    def _reserve(self, extra: int) -> None:
        need = self.n + extra
        if need > len(self._pts):
            cap = max(need, 2 * len(self._pts))
            pts = np.empty((cap, 3))
            pts[: self.n] = self._pts[: self.n]
            ser = np.empty(cap, dtype=np.int64)
            ser[: self.n] = self._pserial[: self.n]
            self._pts, self._pserial = pts, ser

    def add(self, pts: np.ndarray) -> np.ndarray:
        """Insert points; returns the (ascending) indices of the accepted ones."""
        m = len(pts)
        if m == 0:
            return np.empty(0, dtype=np.int64)
        keys = voxel_keys(pts, self.voxel_size)
        order = np.argsort(keys, kind="stable")  # stable: earlier points of a voxel win, as sequential insertion
        ks = keys[order]
        is_start = np.concatenate(([True], ks[1:] != ks[:-1]))
        starts = np.flatnonzero(is_start)
        group = np.cumsum(is_start) - 1
        rank = np.arange(m) - starts[group]
        uk = ks[starts]
        V = len(self.vkeys)
        pos = np.searchsorted(self.vkeys, uk)
        found = np.zeros(len(uk), dtype=bool)
        inside = pos < V
        found[inside] = self.vkeys[pos[inside]] == uk[inside]
        c0 = np.zeros(len(uk), dtype=np.int64)
        c0[found] = self.vcount[pos[found]]
        room = np.maximum(self.max_per_voxel - c0, 0)
        accept_sorted = rank < room[group]
        sizes = np.diff(np.append(starts, m))
        n_acc = np.minimum(sizes, room)
        # existing voxels
        self.vcount[pos[found]] += n_acc[found]
        # new voxels (n_acc > 0 always for them unless max_per_voxel == 0)
        new = ~found & (n_acc > 0)
        n_new = int(new.sum())
        serial_of_group = np.zeros(len(uk), dtype=np.int64)
        serial_of_group[found] = self.vserial[pos[found]]
        if n_new:
            new_serials = np.arange(self.next_serial, self.next_serial + n_new, dtype=np.int64)
            self.next_serial += n_new
            if self.next_serial > len(self.alive):
                alive = np.zeros(max(self.next_serial, 2 * len(self.alive)), dtype=bool)
                alive[: len(self.alive)] = self.alive
                self.alive = alive
            self.alive[new_serials] = True
            serial_of_group[new] = new_serials
            ins = pos[new]
            self.vkeys = np.insert(self.vkeys, ins, uk[new])
            self.vcount = np.insert(self.vcount, ins, n_acc[new])
            self.vfirst = np.insert(self.vfirst, ins, pts[order[starts[new]]], axis=0)
            self.vserial = np.insert(self.vserial, ins, new_serials)
        acc = order[accept_sorted]
        acc_serial = serial_of_group[group[accept_sorted]]
        srt = np.argsort(acc, kind="stable")
        acc, acc_serial = acc[srt], acc_serial[srt]
        k = len(acc)
        self._reserve(k)
        self._pts[self.n: self.n + k] = pts[acc]
        self._pserial[self.n: self.n + k] = acc_serial
        self.n += k
        return acc

    def crop(self, center: np.ndarray, radius: float) -> int:
        """Drop the voxels whose first point lies ``radius`` or more from ``center``; returns how many."""
        if not len(self.vkeys):
            return 0
        d = self.vfirst - center
        keep = np.einsum("ij,ij->i", d, d) < radius * radius
        n_drop = int(len(keep) - keep.sum())
        if n_drop:
            drop = ~keep
            self.alive[self.vserial[drop]] = False
            self.n_dead_points += int(self.vcount[drop].sum())
            self.vkeys, self.vcount = self.vkeys[keep], self.vcount[keep]
            self.vfirst, self.vserial = self.vfirst[keep], self.vserial[keep]
        return n_drop

    def compact(self) -> None:
        """Remove the points of dead voxels from the point buffer (changes point indices)."""
        if self.n_dead_points == 0:
            return
        keep = self.alive[self.serials]
        k = int(keep.sum())
        self._pts[:k] = self.points[keep]
        self._pserial[:k] = self.serials[keep]
        self.n = k
        self.n_dead_points = 0


class _Tree:
    """A cKDTree over a snapshot of points, padded with a far sentinel at index n (cKDTree's "missing")."""

    def __init__(self, pts: np.ndarray, serials: np.ndarray | None):
        self.n = len(pts)
        self.pts = np.vstack([pts, np.full((1, 3), _FAR)])
        self.serials = None if serials is None else np.append(serials, -1)
        self.tree = cKDTree(self.pts[: self.n], leafsize=16, balanced_tree=False, compact_nodes=False)


# --------------------------------------------------------------------------------------------- result


@dataclass
class RegistrationResult:
    """Outcome of one :meth:`Odometry.register_frame` call."""

    T_world_from_base: np.ndarray
    ok: bool
    iterations: int = 0
    fitness: float = 0.0  # fraction of the downsampled frame's points with an inlier correspondence
    rmse_m: float = 0.0  # RMS distance of the inlier correspondences
    correction_m: float = 0.0  # translation of the correction guess -> estimate
    correction_deg: float = 0.0
    n_points: int = 0  # points after downsampling (the ICP source)
    n_correspondences: int = 0  # correspondences within 3 sigma at the last iteration
    sigma_m: float = 0.0  # adaptive threshold used for this frame
    message: str = ""
    T_guess: np.ndarray = field(default_factory=lambda: np.eye(4))
    source_idx: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=np.int64))  # into the input points
    accepted_idx: np.ndarray = field(default_factory=lambda: np.empty(0, dtype=np.int64))  # integrated, into input


# --------------------------------------------------------------------------------------------- odometry


class Odometry:
    """Frame-to-local-map point-to-point ICP with KISS-ICP's adaptive threshold and constant-velocity model.

    Poses are ``T_world_from_base``; the points given to :meth:`register_frame` are in the base frame.
    The first frame gets ``T_world_from_base_init`` (identity by default).
    """

    def __init__(self, voxel_size_m: float = 0.01, frame_voxel_size_m: float = 0.015, max_points_per_voxel: int = 5,
                 local_map_radius_m: float = 3.0, initial_threshold_m: float = 2.0, min_motion_m: float = 0.01,
                 max_range_m: float = 1.0, max_iterations: int = 500, convergence_eps: float = 1e-4,
                 max_correction_m: float = 0.25, max_correction_deg: float = 15.0, min_points: int = 50,
                 min_fitness: float = 0.1, T_world_from_base_init: np.ndarray | None = None, *,
                 kernel_factor: float = 1.0 / 3.0, inlier_factor: float = 3.0, integrate_failed: bool = False,
                 map_frame_voxel_size_m: float | None = None, knn: int = 4, rebuild_fraction: float = 0.2,
                 workers: int = 1):
        for name, value in (("voxel_size_m", voxel_size_m), ("frame_voxel_size_m", frame_voxel_size_m),
                            ("local_map_radius_m", local_map_radius_m), ("initial_threshold_m", initial_threshold_m),
                            ("max_range_m", max_range_m), ("convergence_eps", convergence_eps),
                            ("max_correction_m", max_correction_m), ("max_correction_deg", max_correction_deg),
                            ("kernel_factor", kernel_factor), ("inlier_factor", inlier_factor)):
            if not np.isfinite(value) or value <= 0:
                raise ConfigError(f"odometry.{name} must be a positive number, got {value!r}")
        if max_points_per_voxel < 1 or max_iterations < 1 or knn < 1:
            raise ConfigError("odometry.max_points_per_voxel and odometry.max_iterations must be at least 1")
        if min_motion_m < 0 or min_points < 0 or not 0 <= min_fitness <= 1:
            raise ConfigError("odometry.min_motion_m and min_points must be >= 0, min_fitness in [0, 1]")
        self.voxel_size_m = float(voxel_size_m)
        self.frame_voxel_size_m = float(frame_voxel_size_m)
        self.max_points_per_voxel = int(max_points_per_voxel)
        self.local_map_radius_m = float(local_map_radius_m)
        self.max_range_m = float(max_range_m)
        self.max_iterations = int(max_iterations)
        self.convergence_eps = float(convergence_eps)
        self.max_correction_m = float(max_correction_m)
        self.max_correction_deg = float(max_correction_deg)
        self.min_points = int(min_points)
        self.min_fitness = float(min_fitness)
        self.kernel_factor = float(kernel_factor)
        self.inlier_radius_m = float(inlier_factor) * self.frame_voxel_size_m
        self.integrate_failed = bool(integrate_failed)
        self.knn = int(knn)
        # KISS-ICP integrates the frame downsampled at half the map voxel (the ICP source is 1.5 voxels); the reference
        # integrates the 1.5-voxel source itself. 0 integrates every point.
        self.map_frame_voxel_size_m = 0.5 * self.voxel_size_m if map_frame_voxel_size_m is None \
            else float(map_frame_voxel_size_m)
        self.rebuild_fraction = float(rebuild_fraction)
        self.workers = int(workers)

        self.threshold = AdaptiveThreshold(initial_threshold_m, min_motion_m, max_range_m)
        self.local_map = VoxelStore(voxel_size_m, max_points_per_voxel)
        self.static_map = VoxelStore(voxel_size_m, max_points_per_voxel)
        T0 = np.eye(4) if T_world_from_base_init is None else np.asarray(T_world_from_base_init, dtype=np.float64)
        if T0.shape != (4, 4) or not np.isfinite(T0).all():
            raise ConfigError("T_world_from_base_init must be a finite 4x4 matrix")
        self.last_pose = orthonormalize(T0)
        self.last_delta = np.eye(4)
        self.poses: list[np.ndarray] = []
        self.results: list[RegistrationResult] = []
        self.n_failed = 0
        # search structures
        self._main: _Tree | None = None
        self._main_n = 0  # store points [0, _main_n) are in the main tree
        self._recent: _Tree | None = None
        self._recent_n = -1
        self._static: _Tree | None = None
        self._static_center: np.ndarray | None = None
        self._static_dirty = False
        self._static_margin = 0.5 * self.local_map_radius_m
        self.stats = {"main_rebuilds": 0, "static_rebuilds": 0, "full_queries": 0, "requeried_points": 0}

    # ------------------------------------------------------------------ public API

    def predict_next_pose(self) -> np.ndarray:
        """The constant-velocity guess for the next frame (``last_pose @ last_delta``), before any ICP."""
        return orthonormalize(self.last_pose @ self.last_delta)

    def seed(self, T_world_from_base: np.ndarray, T_delta: np.ndarray | None = None) -> None:
        """Set the motion state: the next guess becomes ``T_world_from_base @ T_delta`` (default: no motion).

        Before the first frame, ``seed(T)`` places the first frame at ``T`` (e.g. the reference session's first pose
        or a global registration result); ``T_delta`` seeds the velocity (pose increment per frame, base frame).
        """
        T = np.asarray(T_world_from_base, dtype=np.float64)
        D = np.eye(4) if T_delta is None else np.asarray(T_delta, dtype=np.float64)
        if T.shape != (4, 4) or D.shape != (4, 4) or not (np.isfinite(T).all() and np.isfinite(D).all()):
            raise ConfigError("seed: expected finite 4x4 matrices")
        self.last_pose, self.last_delta = orthonormalize(T), orthonormalize(D)

    def add_static_points(self, points_world: np.ndarray) -> int:
        """Add reference-map points (e.g. stable features) that take part in registration.

        They live in their own voxel store (same voxel size and per-voxel cap), so they never take the place of the
        current session's points, are never integrated into the session map and are only used within
        ``local_map_radius_m`` of the current position. Returns the number of points kept.
        """
        pts = self._finite(np.asarray(points_world, dtype=np.float64).reshape(-1, 3), self.voxel_size_m)
        acc = self.static_map.add(pts)
        self._static_dirty = True
        return len(acc)

    def map_points(self) -> np.ndarray:
        """The current session's local-map points (world frame)."""
        return self.local_map.alive_points().copy()

    @property
    def sigma_m(self) -> float:
        return self.threshold.sigma

    def register_frame(self, points_base: np.ndarray, T_guess: np.ndarray | None = None) -> RegistrationResult:
        """Estimate the pose of a frame (points in the base frame), integrate it and return the result."""
        pts_in = np.asarray(points_base, dtype=np.float64).reshape(-1, 3)
        if T_guess is None:
            guess = self.predict_next_pose()
        else:
            guess = np.asarray(T_guess, dtype=np.float64)
            if guess.shape != (4, 4) or not np.isfinite(guess).all():
                raise ConfigError("register_frame: T_guess must be a finite 4x4 matrix")
            guess = orthonormalize(guess)
        sigma = self.threshold.sigma
        finite_idx = self._finite_idx(pts_in, min(self.frame_voxel_size_m, self.map_frame_voxel_size_m))
        if self.map_frame_voxel_size_m > 0:
            map_idx = finite_idx[voxel_downsample_indices(pts_in[finite_idx], self.map_frame_voxel_size_m)]
        else:
            map_idx = finite_idx
        src_idx = map_idx[voxel_downsample_indices(pts_in[map_idx], self.frame_voxel_size_m)]
        source = pts_in[src_idx]
        frame = pts_in[map_idx]
        n = len(source)
        res = RegistrationResult(guess.copy(), ok=True, n_points=n, sigma_m=sigma, T_guess=guess.copy(),
                                 source_idx=src_idx)
        if n < max(self.min_points, 1):
            return self._fail(res, f"too few points ({n} after downsampling, need {self.min_points})")
        self._prepare_trees()
        trees = [t for t in (self._main, self._recent, self._static) if t is not None and t.n > 0]
        if not trees:  # first frame: nothing to register against
            res.message = "empty map: pose set to the guess"
            return self._accept(res, frame, map_idx, guess, guess)
        try:
            T, it, dist, n_corr = self._icp(source, guess, trees, 3.0 * sigma, self.kernel_factor * sigma)
        except np.linalg.LinAlgError:
            return self._fail(res, "degenerate ICP system (correspondences do not constrain the pose)", (frame, map_idx))
        res.iterations = it
        res.n_correspondences = n_corr
        inlier_r = min(3.0 * sigma, self.inlier_radius_m)
        inl = dist < inlier_r
        n_inl = int(inl.sum())
        res.fitness = n_inl / n
        res.rmse_m = float(np.sqrt(np.mean(dist[inl] ** 2))) if n_inl else 0.0
        dev = _inv(guess) @ T
        res.correction_m = float(np.linalg.norm(dev[:3, 3]))
        res.correction_deg = float(np.degrees(rotation_angle(dev[:3, :3])))
        res.T_world_from_base = T
        if not np.isfinite(T).all():
            return self._fail(res, "ICP produced a non-finite pose", (frame, map_idx))
        if n_inl < max(self.min_points, self.min_fitness * n):
            return self._fail(res, f"too few inlier correspondences ({n_inl} of {n} points within "
                                   f"{inlier_r:.3f} m; need {max(self.min_points, int(np.ceil(self.min_fitness * n)))})", (frame, map_idx))
        if res.correction_m > self.max_correction_m or res.correction_deg > self.max_correction_deg:
            return self._fail(res, f"ICP correction of the guess too large ({res.correction_m:.3f} m, "
                                   f"{res.correction_deg:.2f} deg; limits {self.max_correction_m} m, "
                                   f"{self.max_correction_deg} deg)", (frame, map_idx))
        return self._accept(res, frame, map_idx, guess, T)

    # ------------------------------------------------------------------ frame bookkeeping

    def _accept(self, res: RegistrationResult, frame, frame_idx, guess, T) -> RegistrationResult:
        self.threshold.update(_inv(guess) @ T)
        self._integrate(res, frame, frame_idx, T)
        self.n_failed = 0
        return res

    def _fail(self, res: RegistrationResult, why: str, frame: tuple | None = None) -> RegistrationResult:
        res.ok = False
        res.message = why
        log.warning("odometry frame %d: %s; keeping the constant-velocity guess", len(self.poses), why)
        res.T_world_from_base = res.T_guess.copy()
        self.n_failed += 1
        if self.integrate_failed and frame is not None:
            self._integrate(res, frame[0], frame[1], res.T_guess)
        else:
            self.last_delta = orthonormalize(_inv(self.last_pose) @ res.T_guess)
            self.last_pose = res.T_guess.copy()
            self.poses.append(self.last_pose.copy())
            self.results.append(res)
        return res

    def _integrate(self, res: RegistrationResult, frame, frame_idx, T) -> None:
        if len(frame):
            world = frame @ T[:3, :3].T + T[:3, 3]
            acc = self.local_map.add(world)
            res.accepted_idx = frame_idx[acc]
        self.local_map.crop(T[:3, 3], self.local_map_radius_m)
        self.last_delta = orthonormalize(_inv(self.last_pose) @ T)
        self.last_pose = T.copy()
        self.poses.append(T.copy())
        self.results.append(res)

    # ------------------------------------------------------------------ search structures

    def _finite_idx(self, pts: np.ndarray, voxel: float) -> np.ndarray:
        lim = _KEY_LIMIT * voxel
        ok = np.isfinite(pts).all(axis=1) & (np.abs(pts) < lim).all(axis=1)
        return np.flatnonzero(ok)

    def _finite(self, pts: np.ndarray, voxel: float) -> np.ndarray:
        return pts[self._finite_idx(pts, voxel)]

    def _prepare_trees(self) -> None:
        lm = self.local_map
        n_recent = lm.n - self._main_n
        if self._main is None or n_recent > self.rebuild_fraction * max(self._main.n, 1) \
                or lm.n_dead_points > self.rebuild_fraction * max(lm.n, 1):
            lm.compact()
            self._main = _Tree(lm.points, lm.serials) if lm.n else None
            self._main_n = lm.n
            self._recent, self._recent_n = None, lm.n
            self.stats["main_rebuilds"] += 1
        elif lm.n != self._recent_n:
            self._recent = _Tree(lm.points[self._main_n:], lm.serials[self._main_n:]) if n_recent else None
            self._recent_n = lm.n
        if self.static_map.n:
            center = self.last_pose[:3, 3]
            if self._static_dirty or self._static is None or \
                    np.linalg.norm(center - self._static_center) > self._static_margin:
                pts = self.static_map.points
                d = pts - center
                r = self.local_map_radius_m + self._static_margin
                sel = np.einsum("ij,ij->i", d, d) < r * r
                self._static = _Tree(pts[sel], None)
                self._static_center = center.copy()
                self._static_dirty = False
                self.stats["static_rebuilds"] += 1

    def _candidates(self, trees: list[_Tree], Q: np.ndarray, ub: float):
        """k nearest candidates of each query point from every tree, their liveness and the bound D."""
        self.stats["full_queries"] += 1
        self.stats["requeried_points"] += len(Q)
        center = self.last_pose[:3, 3]
        r2 = self.local_map_radius_m ** 2
        cands, alives = [], []
        D = np.full(len(Q), np.inf)
        for tr in trees:
            k = min(self.knn, tr.n)
            d, i = tr.tree.query(Q, k=k, distance_upper_bound=ub, workers=self.workers)
            if k == 1:
                d, i = d[:, None], i[:, None]
            if k == self.knn:
                D = np.minimum(D, np.minimum(d[:, -1], ub))
            else:  # the whole tree fits in k: nothing else but points beyond ub
                D = np.minimum(D, ub)
            c = tr.pts[i]
            if tr.serials is None:  # static points: within the radius of the current position
                e = c - center
                alive = np.einsum("ijk,ijk->ij", e, e) < r2
            else:
                s = tr.serials[i]
                alive = (s >= 0) & self.local_map.alive[np.maximum(s, 0)]
            cands.append(c)
            alives.append(alive)
        if len(trees) == 1:
            return cands[0], alives[0], D
        return np.concatenate(cands, axis=1), np.concatenate(alives, axis=1), D

    def _icp(self, source: np.ndarray, guess: np.ndarray, trees: list[_Tree], tau: float, kernel: float):
        """Gauss-Newton point-to-point ICP with cached exact nearest neighbours. Returns T, iterations, distance to
        the nearest map point of each source point at the last iteration (inf beyond tau) and #correspondences."""
        T = guess.copy()
        c = guess[:3, 3].copy()  # linearisation centre
        ub = 2.0 * tau if np.isfinite(tau) else np.inf
        P = source @ T[:3, :3].T + T[:3, 3]
        cand, alive, D = self._candidates(trees, P, ub)
        q0 = P.copy()
        n = len(P)
        ar = np.arange(n)
        k2 = kernel * kernel
        it = 0
        dist = np.full(n, np.inf)
        n_corr = 0
        for it in range(1, self.max_iterations + 1):
            diff = cand - P[:, None, :]
            d2 = np.einsum("ijk,ijk->ij", diff, diff)
            d2[~alive] = np.inf
            j = np.argmin(d2, axis=1)
            best = np.sqrt(d2[ar, j])
            mv = P - q0
            L = D - np.sqrt(np.einsum("ij,ij->i", mv, mv))
            need = np.flatnonzero((best > L) & (L < tau))
            if len(need):
                c2, a2, D2 = self._candidates(trees, P[need], ub)
                cand[need], alive[need], D[need], q0[need] = c2, a2, D2, P[need]
                diff = c2 - P[need, None, :]
                d2n = np.einsum("ijk,ijk->ij", diff, diff)
                d2n[~a2] = np.inf
                jn = np.argmin(d2n, axis=1)
                j[need] = jn
                best[need] = np.sqrt(d2n[np.arange(len(need)), jn])
            dist = np.where(best < tau, best, np.inf)
            corr = np.flatnonzero(best < tau)
            n_corr = len(corr)
            if n_corr < 6:
                raise np.linalg.LinAlgError("too few correspondences")
            p = P[corr] - c
            r = p - (cand[corr, j[corr]] - c)
            r2 = np.einsum("ij,ij->i", r, r)
            w = k2 / (kernel + r2) ** 2
            wp = w[:, None] * p
            cols = np.empty((n_corr, 16))
            cols[:, 0] = w
            cols[:, 1:4] = wp
            cols[:, 4] = wp[:, 0] * p[:, 0]
            cols[:, 5] = wp[:, 0] * p[:, 1]
            cols[:, 6] = wp[:, 0] * p[:, 2]
            cols[:, 7] = wp[:, 1] * p[:, 1]
            cols[:, 8] = wp[:, 1] * p[:, 2]
            cols[:, 9] = wp[:, 2] * p[:, 2]
            cols[:, 10:13] = w[:, None] * r
            cols[:, 13:16] = np.cross(wp, r)
            s = cols.sum(axis=0)
            W, sp = s[0], s[1:4]
            S2 = np.array([[s[4], s[5], s[6]], [s[5], s[7], s[8]], [s[6], s[8], s[9]]])
            A = np.zeros((6, 6))
            A[:3, :3] = W * np.eye(3)
            A[:3, 3:] = -_skew(sp)
            A[3:, :3] = _skew(sp)
            A[3:, 3:] = np.trace(S2) * np.eye(3) - S2
            b = s[10:16]
            dx = np.linalg.solve(A, -b)
            if not np.isfinite(dx).all():
                raise np.linalg.LinAlgError("non-finite ICP step")
            R = so3_exp(dx[3:])
            step = np.eye(4)
            step[:3, :3] = R
            step[:3, 3] = c + dx[:3] - R @ c
            T = orthonormalize(step @ T)
            P = source @ T[:3, :3].T + T[:3, 3]
            if float(np.sqrt(dx @ dx)) < self.convergence_eps:
                break
        return T, it, dist, n_corr


# --------------------------------------------------------------------------------------------- factory


def make_odometry(cfg: "Config", T_init: np.ndarray | None = None) -> Odometry:
    """The odometry of ``cfg.odometry`` (``max_range_m`` = ``cfg.dataset.depth_max_m``)."""
    o = cfg.odometry
    max_range = cfg.dataset.depth_max_m
    if not np.isfinite(max_range) or max_range <= 0:
        raise ConfigError(f"dataset.depth_max_m must be a positive number for the ICP odometry, got {max_range!r}")
    return Odometry(
        voxel_size_m=o.voxel_size_m,
        frame_voxel_size_m=o.frame_voxel_size_m,
        max_points_per_voxel=o.max_points_per_voxel,
        local_map_radius_m=o.local_map_radius_m,
        initial_threshold_m=o.initial_threshold_m,
        min_motion_m=o.min_motion_m,
        max_range_m=max_range,
        max_iterations=o.max_iterations,
        convergence_eps=o.convergence_eps,
        max_correction_m=o.max_correction_m,
        max_correction_deg=o.max_correction_deg,
        min_points=o.min_points,
        min_fitness=o.min_fitness,
        T_world_from_base_init=T_init,
    )
