"""Frame-to-local-map ICP odometry (seed 000 Sec. III-A), after KISS-ICP (Vizzo et al., RA-L 2023).

Per frame, :meth:`Odometry.register_frame` reads like the paper:

1. downsample the frame: at ``map_frame_voxel_size_m`` (half a map voxel, KISS-ICP) for the map and at
   ``frame_voxel_size_m`` for the ICP source; one point of each voxel is kept, drawn at random (seeded), where the
   reference's ``VoxelDownSample`` keeps the first in pixel order;
2. initial guess from the constant-velocity model, ``last_pose @ last_delta`` (or ``T_guess``, e.g. from
   :class:`FeatureMotion`);
3. KISS-ICP's adaptive threshold ``sigma``: correspondences up to ``3 sigma``, a Geman-McClure kernel of scale
   ``sigma``;
4. Gauss-Newton ICP against the local voxel map and the static points of the two-session mode, at most
   ``max_iterations``, until ``|dx| < convergence_eps``;
5. divergence checks: too few points, too few inlier correspondences (``min_fitness``), a correction of the guess
   beyond ``max_correction_*``, a degenerate system. A failed frame keeps the guess (the motion model carries on),
   is logged as a warning, returned with ``ok=False`` and is *not* integrated;
6. integrate the frame (``max_points_per_voxel`` per voxel; voxels whose first point lies ``local_map_radius_m`` or
   more from the new position are dropped) and update the threshold and the motion model.

Where this departs from the reference, and why (measured on the simulated glasshouse row, 150 frames at stride 8,
noise on; drift = end-point error over 2 m travelled):

* Residual: point-to-plane by default (``residual``; point-to-point is one setting away). Point-to-point against a
  map sampled like the frame snaps the sampling grids together; drift 6.7 % of the distance, point-to-plane 0.3 %.
* Voxel sampling: a random point per voxel (``voxel_sample``), not the first in pixel order. The first pixel of a
  voxel is always its top-left one, a choice fixed to the camera, and it biased the heading by about -0.002 deg
  per frame (on the 6 m simulated rows, drift 0.9-1.0 % -> 0.5-0.8 %). The draws come from a generator seeded by
  ``seed``, so the poses stay the same from run to run.
* Threshold scale: the reference's ``initial_threshold 2.0 m`` / ``min_motion_th 0.01 m`` are LiDAR values. At
  ~1.3 cm per frame almost no model error exceeds 1 cm, so ``sigma`` stays near 2 m, every point of the frame is a
  correspondence and the kernel rejects nothing. Defaults here 0.05 m / 1 mm (the config says why).
* Kernel: dimensionally consistent Geman-McClure (``kernel``); the reference's form has a scale of
  ``sqrt(sigma / 3)``.
* Rotations are re-orthonormalised after every product: without it the rigidity error of ``last_delta`` doubles each
  frame and the trajectory explodes after ~50 frames.

Speed (2 cores, numpy + scipy only):

* The local map is a voxel hash kept as numpy arrays (sorted voxel keys with counts, the points in an append
  buffer, voxels dropped by the radius crop marked dead by serial number and removed lazily). Nearest neighbours
  come from ``scipy.spatial.cKDTree`` snapshots: a big tree rebuilt only when the points added since exceed
  ``rebuild_fraction`` of it, plus a small tree of those recent points rebuilt each frame, plus one of the static
  points. All are queried, so the search is exact over the current map: no lag.
* Correspondences are cached across ICP iterations: each source point keeps its ``k`` nearest candidates per tree
  and the bound ``D`` beyond which no other map point lies. A point keeps its nearest candidate while it has moved
  less than half the gap to the next one (a cached candidate, or the bound); otherwise the cached candidates are
  re-ranked, and only points that moved so far that the cache can no longer be trusted are queried again (well
  under 1 % of the points per frame). With ``nn_tolerance_m = 0`` the result equals a full nearest-neighbour search
  in every iteration (a test checks it against brute force). The default tolerance, 0.2 map voxels (2 mm), keeps a
  neighbour that is at most that much farther than the nearest: near-ties no longer flip back and forth, which also
  stops Gauss-Newton from creeping (3.6 instead of 6.9 iterations per frame, 25 % less time, drift unchanged).
* The Gauss-Newton system comes from one (4n x 7) matrix product of stacked weighted Jacobian rows; normals from
  one KD-tree query per frame and closed-form 3x3 eigenvectors. Tree queries are independent per point and all
  reductions have a fixed order (numpy sums; BLAS for a given thread count), so the same input gives the same poses
  bit for bit.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from .errors import ConfigError
from .geometry import in_view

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


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, ``R = I + a [w]x + b [w]x^2`` (scalar arithmetic: this runs once per ICP iteration)."""
    x, y, z = float(w[0]), float(w[1]), float(w[2])
    th2 = x * x + y * y + z * z
    if th2 < 1e-8:  # series: a = sin(t)/t, b = (1 - cos(t))/t^2
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    return np.array([[1.0 - b * (y * y + z * z), -a * z + b * x * y, a * y + b * x * z],
                     [a * z + b * x * y, 1.0 - b * (x * x + z * z), -a * x + b * y * z],
                     [-a * y + b * x * z, a * x + b * y * z, 1.0 - b * (x * x + y * y)]])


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


def solve_constrained(H: np.ndarray, g: np.ndarray, length_m: float, min_ratio: float) -> tuple[np.ndarray, int]:
    """Gauss-Newton step ``H dx = -g`` solved only along well-constrained directions.

    Rotation columns are scaled by ``length_m`` (the submap's radius) so that the six eigenvalues compare in one
    unit; directions with an eigenvalue below ``min_ratio`` times the largest are degenerate (e.g. along a row
    when only the floor and pipes parallel to it are seen) and get no step: there the prior (the current estimate)
    is kept rather than a value fitted to noise."""
    S = np.diag([1.0, 1.0, 1.0, 1.0 / length_m, 1.0 / length_m, 1.0 / length_m])
    Hs = S @ H @ S
    w, V = np.linalg.eigh(0.5 * (Hs + Hs.T))
    if not np.isfinite(w).all() or w[-1] <= 0:
        return np.zeros(6), 6
    good = w > min_ratio * w[-1]
    gs = S @ g
    dxs = -(V[:, good] @ ((V[:, good].T @ gs) / w[good]))
    return S @ dxs, int((~good).sum())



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


class VoxelStore:
    """A voxel hash of points (and normals) as numpy arrays: at most ``max_points_per_voxel`` points per voxel, first
    come first kept. Voxels carry a serial number; a voxel dropped by :meth:`crop` is marked dead at once
    (O(voxels)) and its points leave the point buffer at the next :meth:`compact`."""

    def __init__(self, voxel_size_m: float, max_points_per_voxel: int):
        self.voxel_size = float(voxel_size_m)
        self.max_per_voxel = int(max_points_per_voxel)
        self._pts = np.empty((4096, 3))
        self._nrm = np.empty((4096, 3))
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
    def normals(self) -> np.ndarray:
        return self._nrm[: self.n]

    @property
    def serials(self) -> np.ndarray:
        return self._pserial[: self.n]

    def alive_mask(self) -> np.ndarray:
        return self.alive[self.serials]

    @property
    def n_voxels(self) -> int:
        return len(self.vkeys)

    def _reserve(self, extra: int) -> None:
        need = self.n + extra
        if need > len(self._pts):
            cap = max(need, 2 * len(self._pts))
            for name in ("_pts", "_nrm", "_pserial"):
                old = getattr(self, name)
                new = np.empty((cap,) + old.shape[1:], dtype=old.dtype)
                new[: self.n] = old[: self.n]
                setattr(self, name, new)

    def add(self, pts: np.ndarray) -> np.ndarray:
        """Insert points; returns the (ascending) indices of the accepted ones. Their normals are set to zero (see
        :meth:`set_normals`)."""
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
        self.vcount[pos[found]] += n_acc[found]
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
        self._nrm[self.n: self.n + k] = 0.0
        self._pserial[self.n: self.n + k] = acc_serial
        self.n += k
        return acc

    def set_normals(self, start: int, normals: np.ndarray) -> None:
        self._nrm[start: start + len(normals)] = normals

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
        keep = self.alive_mask()
        k = int(keep.sum())
        self._pts[:k] = self.points[keep]
        self._nrm[:k] = self.normals[keep]
        self._pserial[:k] = self.serials[keep]
        self.n = k
        self.n_dead_points = 0


class _Tree:
    """A cKDTree over a snapshot of points, with their normals alongside (one (n+1, 6) array, so a candidate costs one
    gather), padded with a far sentinel at index n (cKDTree's "missing" index)."""

    def __init__(self, pts: np.ndarray, normals: np.ndarray, serials: np.ndarray | None):
        self.n = len(pts)
        self.data = np.zeros((self.n + 1, 6))
        self.data[: self.n, :3] = pts
        self.data[: self.n, 3:] = normals
        self.data[self.n, :3] = _FAR
        self.serials = None if serials is None else np.append(serials, -1)
        self.tree = cKDTree(pts, leafsize=16, balanced_tree=False, compact_nodes=False)

    @property
    def pts(self) -> np.ndarray:
        return self.data[:, :3]


# --------------------------------------------------------------------------------------------- result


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


# --------------------------------------------------------------------------------------------- odometry


class Odometry:
    """Frame-to-local-map ICP with KISS-ICP's adaptive threshold, robust kernel and constant-velocity model.

    Poses are ``T_world_from_base``; the points given to :meth:`register_frame` are in the base frame.
    The first frame gets ``T_world_from_base_init`` (identity by default).

    The positional arguments are those of ``OdometryConfig`` (``max_range_m`` = the depth range's maximum); the
    keyword-only ones are implementation choices, documented in the module docstring:

    * ``residual``: "point_to_plane" (default) or "point_to_point" (the paper's and KISS-ICP's). Point-to-plane
      measures each residual along the map point's normal (estimated once, when the point enters the map, from the
      PCA of its frame's points within ``normal_radius_m``, default 3 map voxels); map points without a planar
      neighbourhood keep the point-to-point residual; ``plane_regularization`` adds that times the point-to-point
      term to every correspondence (keeps single-plane views solvable).
    * ``kernel``: "geman_mcclure", weight ``(k^2 / (k^2 + e^2))^2`` with ``k = kernel_factor * sigma`` (default
      ``sigma``, as current KISS-ICP); "kiss" is KISS-ICP's and the reference's ``k^2 / (k + e^2)^2``, which mixes
      metres and square metres: its scale is ``sqrt(k)``, 18 cm for ``k`` = 3.3 cm, so at RGB-D scale it hardly
      down-weights anything.
    * ``inlier_factor``: a correspondence within ``inlier_factor * frame_voxel_size_m`` counts for ``fitness``.
    * ``integrate_failed``: integrate a failed frame at its guess anyway (default: not, its data are suspect,
      unless ``max_consecutive_failures`` frames in a row failed: then the map is re-seeded at the guess, or the
      odometry would stay lost once the camera has left the mapped area).
    * ``map_frame_voxel_size_m``: the frame is downsampled at this size before it enters the map (default half a
      map voxel, as KISS-ICP; the ICP source is ``frame_voxel_size_m``).
    * ``knn``, ``rebuild_fraction``, ``workers``: search-structure tuning (candidates per tree, when the big tree is
      rebuilt, cKDTree query threads; more threads did not pay on 2 shared cores).
    * ``nn_tolerance_m``: a correspondence may be this much farther than the exact nearest map point (default 0.2
      map voxels; 0 = exact).
    * ``voxel_sample``: "random" (default; one point per voxel drawn with a generator seeded by ``seed``) or "first"
      (the first point in input order, the reference's).
    * ``view``: an :class:`OdometryView`; with it only the points the previous frame had in view are registered
      (``odometry.seen_points_only``), all are integrated.
    """

    def __init__(self, voxel_size_m: float = 0.01, frame_voxel_size_m: float = 0.015, max_points_per_voxel: int = 5,
                 local_map_radius_m: float = 3.0, initial_threshold_m: float = 0.05, min_motion_m: float = 0.001,
                 max_range_m: float = 1.0, max_iterations: int = 500, convergence_eps: float = 1e-4,
                 max_correction_m: float = 0.25, max_correction_deg: float = 15.0, min_points: int = 50,
                 min_fitness: float = 0.1, T_world_from_base_init: np.ndarray | None = None, *,
                 residual: str = "point_to_plane", plane_regularization: float = 0.001,
                 normal_radius_m: float | None = None, normal_support_voxel_m: float | None = None,
                 kernel: str = "geman_mcclure", kernel_factor: float = 1.0, inlier_factor: float = 3.0,
                 integrate_failed: bool = False, map_frame_voxel_size_m: float | None = None, knn: int = 5,
                 rebuild_fraction: float = 0.2, workers: int = 1, max_consecutive_failures: int = 5,
                 nn_tolerance_m: float | None = None, voxel_sample: str = "random", seed: int = 0,
                 depth_noise_base_m: float = 0.0, depth_noise_quadratic_per_m: float = 0.0,
                 min_eigen_ratio: float = 0.0, view: OdometryView | None = None):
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
        if residual not in ("point_to_point", "point_to_plane"):
            raise ConfigError(f"odometry.residual: expected point_to_point or point_to_plane, got {residual!r}")
        if not plane_regularization >= 0:
            raise ConfigError("odometry.plane_regularization must be >= 0")
        if voxel_sample not in ("random", "first"):
            raise ConfigError(f"odometry voxel_sample: expected random or first, got {voxel_sample!r}")
        self._rng = np.random.default_rng(seed) if voxel_sample == "random" else None
        if kernel not in ("geman_mcclure", "kiss"):
            raise ConfigError(f"odometry kernel: expected geman_mcclure or kiss, got {kernel!r}")
        self.kernel = kernel
        if not (depth_noise_base_m >= 0 and depth_noise_quadratic_per_m >= 0 and 0 <= min_eigen_ratio < 1):
            raise ConfigError("odometry.depth_noise_* must be >= 0 and min_eigen_ratio in [0, 1)")
        self.depth_noise_base_m = float(depth_noise_base_m)
        self.depth_noise_quadratic_per_m = float(depth_noise_quadratic_per_m)
        self.min_eigen_ratio = float(min_eigen_ratio)
        self.view = view
        self.last_degenerate_dims = 0
        self._frame_length_m = 1.0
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
        self.residual = residual
        self.plane_regularization = float(plane_regularization)
        self.normal_radius_m = 3.0 * self.voxel_size_m if normal_radius_m is None else float(normal_radius_m)
        self.normal_support_voxel_m = self.voxel_size_m if normal_support_voxel_m is None \
            else float(normal_support_voxel_m)
        self.kernel_factor = float(kernel_factor)
        self.inlier_radius_m = float(inlier_factor) * self.frame_voxel_size_m
        self.integrate_failed = bool(integrate_failed)
        self.max_consecutive_failures = max(1, int(max_consecutive_failures))
        # KISS-ICP integrates the frame downsampled at half the map voxel (its ICP source is 1.5 voxels); the
        # reference integrates the 1.5-voxel source itself.
        self.map_frame_voxel_size_m = 0.5 * self.voxel_size_m if map_frame_voxel_size_m is None \
            else float(map_frame_voxel_size_m)
        if not self.map_frame_voxel_size_m > 0:
            raise ConfigError("map_frame_voxel_size_m must be positive")
        self.knn = int(knn)
        self.nn_tolerance_m = 0.2 * self.voxel_size_m if nn_tolerance_m is None else float(nn_tolerance_m)
        self.rebuild_fraction = float(rebuild_fraction)
        self.workers = int(workers)
        self._key_limit_m = 0.5 * _KEY_LIMIT * min(self.voxel_size_m, self.frame_voxel_size_m,
                                                   self.map_frame_voxel_size_m)

        self.threshold = AdaptiveThreshold(initial_threshold_m, min_motion_m, max_range_m)
        self.local_map = VoxelStore(voxel_size_m, max_points_per_voxel)
        self.static_map = VoxelStore(voxel_size_m, max_points_per_voxel)
        T0 = np.eye(4) if T_world_from_base_init is None else np.asarray(T_world_from_base_init, dtype=np.float64)
        if T0.shape != (4, 4) or not np.isfinite(T0).all():
            raise ConfigError("T_world_from_base_init must be a finite 4x4 matrix")
        self.last_pose = orthonormalize(T0)
        self.last_delta = np.eye(4)
        self.poses: list[np.ndarray] = []
        self.n_failed = 0  # consecutive failed frames
        self.n_failed_total = 0
        # search structures
        self._main: _Tree | None = None
        self._main_n = 0  # store points [0, _main_n) are in the main tree
        self._recent: _Tree | None = None
        self._recent_n = -1
        self._static: _Tree | None = None
        self._static_center: np.ndarray | None = None
        self._static_dirty = False
        self._static_margin = 0.5 * self.local_map_radius_m
        self.stats = {"frames": 0, "main_rebuilds": 0, "static_rebuilds": 0, "queries": 0, "queried_points": 0,
                      "iterations": 0, "t_total": 0.0, "t_prepare": 0.0, "t_trees": 0.0, "t_icp": 0.0,
                      "t_query": 0.0, "t_integrate": 0.0, "t_normals": 0.0}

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
        """Add reference-map points (e.g. the stable features of Sec. III-D) that take part in registration.

        They live in their own voxel store (same voxel size and per-voxel cap), so they never take the place of the
        current session's points (the reference code inserts them into the session's voxels, where they block
        current points), are never integrated into the session map, and are used only within
        ``local_map_radius_m`` of the current position. Returns the number of points kept.
        """
        pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        pts = pts[self._valid_idx(pts)]
        start = self.static_map.n
        acc = self.static_map.add(pts)
        if self.residual == "point_to_plane" and len(acc):
            allpts = self.static_map.points
            self.static_map.set_normals(start, estimate_normals(allpts, allpts[start:], self.normal_radius_m,
                                                                workers=self.workers))
        self._static_dirty = True
        return len(acc)

    def map_points(self) -> np.ndarray:
        """The current session's local-map points (world frame)."""
        return self.local_map.points[self.local_map.alive_mask()].copy()

    @property
    def sigma_m(self) -> float:
        return self.threshold.sigma

    def register_frame(self, points_base: np.ndarray, T_guess: np.ndarray | None = None,
                       depth_m: np.ndarray | None = None) -> RegistrationResult:
        """Estimate the pose of a frame (points in the base frame), integrate it and return the result.

        ``T_guess`` replaces the constant-velocity guess (e.g. wheel odometry or a feature-based estimate).
        ``depth_m (N,)``: each point's depth along the optical axis; with a depth-noise model (``depth_noise_*``)
        each residual is weighted by the inverse variance of its depth, ``1 / sigma(z)^2`` relative to 1 m.
        """
        t0 = time.perf_counter()
        try:
            return self._register(points_base, T_guess, depth_m)
        finally:
            self.stats["frames"] += 1
            self.stats["t_total"] += time.perf_counter() - t0

    def _register(self, points_base: np.ndarray, T_guess: np.ndarray | None,
                  depth_m: np.ndarray | None = None) -> RegistrationResult:
        t0 = time.perf_counter()
        pts_in = np.asarray(points_base, dtype=np.float64).reshape(-1, 3)
        if T_guess is None:
            guess = self.predict_next_pose()
        else:
            guess = np.asarray(T_guess, dtype=np.float64)
            if guess.shape != (4, 4) or not np.isfinite(guess).all():
                raise ConfigError("register_frame: T_guess must be a finite 4x4 matrix")
            guess = orthonormalize(guess)
        sigma = self.threshold.sigma
        valid_idx = self._valid_idx(pts_in)
        if self._rng is not None:  # "first of a voxel" in a random order: a random point of each voxel
            valid_idx = valid_idx[self._rng.permutation(len(valid_idx))]
        map_idx = valid_idx[voxel_downsample_indices(pts_in[valid_idx], self.map_frame_voxel_size_m)]
        src_idx = map_idx[voxel_downsample_indices(pts_in[map_idx], self.frame_voxel_size_m)]
        source = pts_in[src_idx]
        frame = (pts_in[map_idx], map_idx)
        n = len(source)
        res = RegistrationResult(guess.copy(), ok=True, n_points=n, n_registered=n, sigma_m=sigma,
                                 T_guess=guess.copy(), source_idx=src_idx)
        t1 = time.perf_counter()
        self.stats["t_prepare"] += t1 - t0
        if n < max(self.min_points, 1):
            return self._fail(res, f"too few points ({n} after downsampling, need {self.min_points})")
        self._prepare_trees()
        trees = [t for t in (self._main, self._recent, self._static) if t is not None and t.n > 0]
        t2 = time.perf_counter()
        self.stats["t_trees"] += t2 - t1
        if not trees:  # first frame: nothing to register against
            res.message = "empty map: pose set to the guess"
            return self._accept(res, frame, guess, guess)
        w_noise = None if depth_m is None else self.noise_weights(np.asarray(depth_m, np.float64)[src_idx])
        seen = self._seen_before(source, guess)
        if seen is not None:
            source, w_noise = source[seen], None if w_noise is None else w_noise[seen]
            n = res.n_registered = len(source)
        try:
            T, it, dist, n_corr = self._icp(source, guess, trees, 3.0 * sigma, self.kernel_factor * sigma, w_noise)
        except np.linalg.LinAlgError:
            return self._fail(res, "degenerate ICP system (correspondences do not constrain the pose)", frame)
        finally:
            self.stats["t_icp"] += time.perf_counter() - t2
        res.iterations = it
        res.n_correspondences = n_corr
        res.degenerate_dims = self.last_degenerate_dims
        inlier_r = min(3.0 * sigma, self.inlier_radius_m)
        inl = dist < inlier_r
        n_inl = int(inl.sum())
        res.fitness = n_inl / n
        res.rmse_m = float(np.sqrt(np.mean(dist[inl] ** 2))) if n_inl else 0.0
        dev = _inv(guess) @ T
        res.correction_m = float(np.linalg.norm(dev[:3, 3]))
        res.correction_deg = float(np.degrees(rotation_angle(dev[:3, :3])))
        res.T_world_from_base = T
        need = max(self.min_points, int(np.ceil(self.min_fitness * n)))
        if n_inl < need:
            return self._fail(res, f"too few inlier correspondences ({n_inl} of {n} points within "
                                   f"{inlier_r:.3f} m of the map; need {need})", frame)
        if res.correction_m > self.max_correction_m or res.correction_deg > self.max_correction_deg:
            return self._fail(res, f"ICP correction of the guess too large ({res.correction_m:.3f} m, "
                                   f"{res.correction_deg:.2f} deg; limits {self.max_correction_m} m, "
                                   f"{self.max_correction_deg} deg)", frame)
        return self._accept(res, frame, guess, T)

    def _seen_before(self, source: np.ndarray, guess: np.ndarray) -> np.ndarray | None:
        """Mask of the source points (base frame, placed by ``guess``) that the previous frame had in view, or None
        to register them all. The rest is new ground: its nearest map points lie on the map's border, behind, and
        would pull the estimate back along the motion (the faster the robot, the more of the frame that is). Only
        without a static map: a reference map also covers what this session has not seen yet."""
        if self.view is None or not self.poses or (self._static is not None and self._static.n > 0):
            return None
        v = self.view
        # the previous camera in this frame's base frame as the guess places it: one transform of the points
        T_base_from_prevcam = _inv(guess) @ self.poses[-1] @ v.T_base_from_cam
        seen = in_view(source, T_base_from_prevcam, v.K, v.width, v.height, v.depth_min_m, v.depth_max_m)
        return seen if int(seen.sum()) >= max(self.min_points, 1) and not seen.all() else None

    # ------------------------------------------------------------------ frame bookkeeping

    def _accept(self, res: RegistrationResult, frame, guess, T) -> RegistrationResult:
        self.threshold.update(_inv(guess) @ T)
        self._integrate(res, frame, T)
        self.n_failed = 0
        return res

    def _fail(self, res: RegistrationResult, why: str, frame: tuple | None = None) -> RegistrationResult:
        res.ok = False
        res.message = why
        log.warning("odometry frame %d: %s; keeping the guess", len(self.poses), why)
        res.T_world_from_base = res.T_guess.copy()
        self.n_failed += 1
        self.n_failed_total += 1
        reseed = self.n_failed >= self.max_consecutive_failures
        if frame is not None and (self.integrate_failed or reseed):
            if reseed and not self.integrate_failed:
                log.warning("odometry: %d failed frames in a row; integrating this one at its guess to re-seed the "
                            "local map", self.n_failed)
                res.message += "; integrated at the guess (re-seed)"
                self.n_failed = 0
            self._integrate(res, frame, res.T_guess)
        else:
            self._set_pose(res.T_guess)
        return res

    def _set_pose(self, T: np.ndarray) -> None:
        self.last_delta = orthonormalize(_inv(self.last_pose) @ T)
        self.last_pose = T.copy()
        self.poses.append(T.copy())

    def _integrate(self, res: RegistrationResult, frame, T) -> None:
        t0 = time.perf_counter()
        pts, idx = frame
        if len(pts):
            lm = self.local_map
            start = lm.n
            world = pts @ T[:3, :3].T + T[:3, 3]
            ok = np.flatnonzero((np.abs(world) < self._key_limit_m).all(axis=1))
            acc = ok[lm.add(world[ok])]
            res.accepted_idx = idx[acc]
            if self.residual == "point_to_plane" and len(acc):
                t1 = time.perf_counter()
                support = world[ok][voxel_downsample_indices(world[ok], self.normal_support_voxel_m)]
                lm.set_normals(start, estimate_normals(support, world[acc], self.normal_radius_m,
                                                       workers=self.workers))
                self.stats["t_normals"] += time.perf_counter() - t1
        self.local_map.crop(T[:3, 3], self.local_map_radius_m)
        self._set_pose(T)
        self.stats["t_integrate"] += time.perf_counter() - t0

    # ------------------------------------------------------------------ search structures

    def _valid_idx(self, pts: np.ndarray) -> np.ndarray:
        ok = np.isfinite(pts).all(axis=1) & (np.abs(pts) < self._key_limit_m).all(axis=1)
        return np.flatnonzero(ok)

    def _prepare_trees(self) -> None:
        lm = self.local_map
        n_recent = lm.n - self._main_n
        if self._main is None or n_recent > self.rebuild_fraction * max(self._main.n, 1) \
                or lm.n_dead_points > self.rebuild_fraction * max(lm.n, 1):
            lm.compact()
            self._main = _Tree(lm.points, lm.normals, lm.serials) if lm.n else None
            self._main_n = lm.n
            self._recent, self._recent_n = None, lm.n
            self.stats["main_rebuilds"] += 1
        elif lm.n != self._recent_n:
            m0 = self._main_n
            self._recent = _Tree(lm.points[m0:], lm.normals[m0:], lm.serials[m0:]) if n_recent else None
            self._recent_n = lm.n
        if self.static_map.n:
            center = self.last_pose[:3, 3]
            if self._static_dirty or self._static is None or \
                    np.linalg.norm(center - self._static_center) > self._static_margin:
                sm = self.static_map
                d = sm.points - center
                r = self.local_map_radius_m + self._static_margin
                sel = np.einsum("ij,ij->i", d, d) < r * r
                self._static = _Tree(sm.points[sel], sm.normals[sel], None) if sel.any() else None
                self._static_center = center.copy()
                self._static_dirty = False
                self.stats["static_rebuilds"] += 1

    def _candidates(self, trees: list[_Tree], Q: np.ndarray, ub: float):
        """The k nearest map points of each query point from every tree (points, normals) and the bound D: every map
        point not among the candidates is at least D away from its query point. Candidates that are not part of the
        local map (dropped voxels, static points beyond the radius, cKDTree's "missing") are moved far away."""
        t0 = time.perf_counter()
        center = self.last_pose[:3, 3]
        r2 = self.local_map_radius_m ** 2
        parts = []
        D = np.full(len(Q), ub)
        for tr in trees:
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
            c[dead, :3] = _FAR
            parts.append(c)
        self.stats["queries"] += 1
        self.stats["queried_points"] += len(Q)
        self.stats["t_query"] += time.perf_counter() - t0
        c = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)
        return c[:, :, :3], c[:, :, 3:], D

    _check_nn = False  # testing aid: verify every iteration's correspondences by brute force

    def _assert_exact(self, trees: list[_Tree], P: np.ndarray, best: np.ndarray, tau: float) -> None:
        center = self.last_pose[:3, 3]
        pts = []
        for tr in trees:
            x = tr.pts[: tr.n]
            if tr.serials is None:
                keep = np.einsum("ij,ij->i", x - center, x - center) < self.local_map_radius_m ** 2
            else:
                keep = self.local_map.alive[tr.serials[: tr.n]]
            pts.append(x[keep])
        d, _ = cKDTree(np.vstack(pts)).query(P, k=1)
        inside = (d < tau) | (best < tau)
        if (best[inside] < d[inside] - 1e-9).any() or (best[inside] > d[inside] + self.nn_tolerance_m + 1e-9).any():
            raise AssertionError("cached nearest neighbours differ from a brute-force search by more than "
                                 f"nn_tolerance_m = {self.nn_tolerance_m} m")

    @staticmethod
    def _nearest_and_gap(cand: np.ndarray, q: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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

    def noise_weights(self, depth_m: np.ndarray) -> np.ndarray | None:
        """Inverse-variance weights of points at ``depth_m``, 1 at 1 m: ``sigma(z) = a + b z^2`` (structured light,
        stereo and, roughly, time-of-flight sensors all lose precision with the square of the range; Khoshelham and
        Elberink 2012 for the Kinect). None without a noise model."""
        a, b = self.depth_noise_base_m, self.depth_noise_quadratic_per_m
        if a + b <= 0:
            return None
        z = np.where(np.isfinite(depth_m), depth_m, 1.0)
        return ((a + b) / (a + b * z * z)) ** 2

    def _icp(self, source: np.ndarray, guess: np.ndarray, trees: list[_Tree], tau: float, kernel: float,
             w_noise: np.ndarray | None = None):
        """Gauss-Newton ICP with cached exact nearest neighbours. Returns T, iterations, the distance to the nearest
        map point of each source point at the last iteration (inf beyond tau) and the number of correspondences."""
        T = guess.copy()
        c = guess[:3, 3].copy()  # linearisation centre: the guess position
        ub = 2.0 * tau
        tau2 = tau * tau
        n = len(source)
        ar = np.arange(n)
        R, t = T[:3, :3].copy(), T[:3, 3] - c
        Pc = source @ np.ascontiguousarray(R.T) + t  # source in world, relative to c
        cand, candn, D = self._candidates(trees, Pc + c, ub)
        cand -= c
        q0 = Pc.copy()  # where each point's candidates were queried
        qref = Pc.copy()  # where its nearest candidate was last established
        j1, gap = self._nearest_and_gap(cand, q0, D)
        tol = 0.5 * self.nn_tolerance_m
        gap2 = np.where(gap >= 0, (gap + tol) ** 2, -1.0)
        q1, n1 = cand[ar, j1], candn[ar, j1]  # the nearest candidate of every point (and its normal)
        k2 = kernel * kernel
        planes = self.residual == "point_to_plane"
        gm = self.kernel == "geman_mcclure"
        lam = self.plane_regularization if planes else 1.0
        # stacked, weighted Jacobian rows [J | r] per correspondence: one plane row (n . r) and three point rows
        M = np.zeros((n, 4, 7))
        M[:, 1, 0] = M[:, 2, 1] = M[:, 3, 2] = 1.0
        it = 0
        degenerate = 0
        self._frame_length_m = max(float(np.sqrt(np.mean(np.einsum("ij,ij->i", Pc, Pc)))), 0.1)
        for it in range(1, self.max_iterations + 1):
            if it > 1:
                Pc = source @ np.ascontiguousarray(R.T) + t
            # exact nearest neighbours: the nearest candidate found at ``qref`` stays the nearest map point while the
            # point has moved from there by less than half the gap to the next one (cached or, beyond the bound,
            # not); otherwise re-rank the cached candidates, and query the trees again when even the cached set can
            # no longer be trusted (the point moved too far from where it was queried, ``q0``).
            mv = Pc - qref
            slow = np.flatnonzero(~(np.einsum("ij,ij->i", mv, mv) <= gap2))
            if len(slow):
                P_s = Pc[slow]
                diff = cand[slow] - P_s[:, None, :]
                d2 = np.einsum("ijk,ijk->ij", diff, diff)
                two = np.partition(d2, 1, axis=1)[:, :2] if d2.shape[1] > 1 else np.hstack([d2, d2 + np.inf])
                js = np.argmin(d2, axis=1)
                b1, b2 = np.sqrt(two[:, 0]), np.sqrt(two[:, 1])
                m0 = P_s - q0[slow]
                L = D[slow] - np.sqrt(np.einsum("ij,ij->i", m0, m0))  # no uncached map point is nearer than L
                need = (b1 > L) & (L < tau)
                with np.errstate(invalid="ignore"):
                    g = 0.5 * (np.minimum(b2, L) - b1)
                g[need | ~np.isfinite(g)] = -1.0
                j1[slow], qref[slow] = js, P_s
                gap2[slow] = np.where(g >= 0, (g + tol) ** 2, -1.0)
                q1[slow], n1[slow] = cand[slow, js], candn[slow, js]
                if need.any():
                    nd = slow[need]
                    c2, n2, D2 = self._candidates(trees, Pc[nd] + c, ub)
                    c2 -= c
                    cand[nd], candn[nd], D[nd], q0[nd], qref[nd] = c2, n2, D2, Pc[nd], Pc[nd]
                    jn, gn = self._nearest_and_gap(c2, Pc[nd], D2)
                    ar_n = np.arange(len(nd))
                    j1[nd], gap2[nd] = jn, np.where(gn >= 0, (gn + tol) ** 2, -1.0)
                    q1[nd], n1[nd] = c2[ar_n, jn], n2[ar_n, jn]
            qn, nn = q1, n1
            r = Pc - qn
            r2 = np.einsum("ij,ij->i", r, r)
            if self._check_nn:  # testing aid: compare with a brute-force search over the live map
                self._assert_exact(trees, Pc + c, np.sqrt(r2), tau)
            corr = r2 < tau2
            n_corr = int(np.count_nonzero(corr))
            if n_corr < 6:
                raise np.linalg.LinAlgError("too few correspondences")
            if planes:  # points whose map neighbour has no normal keep the full point-to-point residual
                rn = np.einsum("ij,ij->i", nn, r)
                lam_i = np.where(np.einsum("ij,ij->i", nn, nn) > 0.5, lam, 1.0)
                e2 = rn * rn + lam_i * r2
            else:
                e2 = r2
            w = (k2 / (k2 + e2)) ** 2 if gm else k2 / (kernel + e2) ** 2
            w *= corr
            if w_noise is not None:
                w *= w_noise
            sw_pt = np.sqrt(lam_i * w) if planes else np.sqrt(w)
            if planes:  # plane row: J = [n, p x n], residual n . r
                sw = np.sqrt(w)
                M[:, 0, :3] = nn * sw[:, None]
                M[:, 0, 3] = (Pc[:, 1] * nn[:, 2] - Pc[:, 2] * nn[:, 1]) * sw
                M[:, 0, 4] = (Pc[:, 2] * nn[:, 0] - Pc[:, 0] * nn[:, 2]) * sw
                M[:, 0, 5] = (Pc[:, 0] * nn[:, 1] - Pc[:, 1] * nn[:, 0]) * sw
                M[:, 0, 6] = rn * sw
            # point rows: J = [I, -[p]x], residual r
            px, py, pz = Pc[:, 0] * sw_pt, Pc[:, 1] * sw_pt, Pc[:, 2] * sw_pt
            M[:, 1, 0] = M[:, 2, 1] = M[:, 3, 2] = sw_pt
            M[:, 1, 4], M[:, 1, 5] = pz, -py
            M[:, 2, 3], M[:, 2, 5] = -pz, px
            M[:, 3, 3], M[:, 3, 4] = py, -px
            M[:, 1:, 6] = r * sw_pt[:, None]
            Mf = M.reshape(-1, 7) if planes else M[:, 1:, :].reshape(-1, 7)
            H = Mf.T @ Mf
            if self.min_eigen_ratio > 0:  # no step along directions the frame does not constrain
                dx, n_deg = solve_constrained(H[:6, :6], H[:6, 6], self._frame_length_m, self.min_eigen_ratio)
                degenerate = max(degenerate, n_deg)
            else:
                dx = np.linalg.solve(H[:6, :6], -H[:6, 6])
            if not np.isfinite(dx).all():
                raise np.linalg.LinAlgError("non-finite ICP step")
            dR = so3_exp(dx[3:])
            R = dR @ R
            t = dR @ t + dx[:3]
            if it % 10 == 0:
                R = orthonormalize(np.vstack([np.hstack([R, t[:, None]]), [0, 0, 0, 1]]))[:3, :3]
            if float(np.sqrt(dx @ dx)) < self.convergence_eps:
                break
        self.stats["iterations"] += it
        self.last_degenerate_dims = degenerate
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = t + c
        best = np.sqrt(r2)
        return orthonormalize(T), it, np.where(best < tau, best, np.inf), n_corr


# --------------------------------------------------------------------------------------------- feature guess


class FeatureMotion:
    """Relative motion of consecutive RGB-D frames from ORB features and PnP-RANSAC (``initial_guess: features``):
    an initial guess for the ICP where the constant-velocity model breaks down (hand-held cameras, large or
    irregular motion between frames).

    The previous frame's keypoints are back-projected with its depth; the current frame's matched keypoints
    (Lowe ratio test) give 2D-3D correspondences, solved by ``cv2.solvePnPRansac`` (EPnP) and refined with
    Levenberg-Marquardt on the inliers. PnP needs depth in one frame only and measures the error in pixels, so far,
    noisy depth (5-8 m on a Kinect) still constrains the rotation. :meth:`estimate` is called once per frame, in
    order, with the RGB image and depth (metres) and returns ``T_prevbase_from_base`` (this frame's pose in the
    previous frame's base frame) or None (first frame, too few inliers). Deterministic: ORB, brute-force matching
    and OpenCV's RANSAC (fixed internal seed) are.
    """

    def __init__(self, K: np.ndarray, T_base_from_cam: np.ndarray, depth_min_m: float, depth_max_m: float,
                 n_features: int = 2000, ratio: float = 0.8, min_inliers: int = 20, reprojection_px: float = 3.0,
                 ransac_iterations: int = 1000):
        self.K = np.asarray(K, dtype=np.float64)
        self.T_base_from_cam = np.asarray(T_base_from_cam, dtype=np.float64)
        self.depth_min_m, self.depth_max_m = float(depth_min_m), float(depth_max_m)
        self.n_features = int(n_features)
        self.ratio = float(ratio)
        self.min_inliers = int(min_inliers)
        self.reprojection_px = float(reprojection_px)
        self.ransac_iterations = int(ransac_iterations)
        self._prev: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.last_inliers = 0
        self.last_matches = 0

    def estimate(self, rgb: np.ndarray, depth_m: np.ndarray) -> np.ndarray | None:
        import cv2

        from .geometry import backproject

        gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
        kps, desc = cv2.ORB_create(nfeatures=self.n_features).detectAndCompute(gray, None)
        if desc is None or len(kps) < 6:
            self._prev = None
            return None
        uv = np.array([kp.pt for kp in kps], dtype=np.float64)
        u = np.clip(np.round(uv[:, 0]).astype(int), 0, depth_m.shape[1] - 1)
        v = np.clip(np.round(uv[:, 1]).astype(int), 0, depth_m.shape[0] - 1)
        z = depth_m[v, u].astype(np.float64)
        has_depth = np.isfinite(z) & (z > self.depth_min_m) & (z < self.depth_max_m)
        xyz = np.full((len(kps), 3), np.nan)
        xyz[has_depth] = backproject(uv[has_depth, 0], uv[has_depth, 1], z[has_depth], self.K)
        prev, self._prev = self._prev, (uv, desc, xyz)
        self.last_inliers = self.last_matches = 0
        if prev is None:
            return None
        p_uv, p_desc, p_xyz = prev
        pairs = cv2.BFMatcher(cv2.NORM_HAMMING).knnMatch(desc, p_desc, k=2)
        good = [(m.queryIdx, m.trainIdx) for m, *rest in (p for p in pairs if len(p) >= 1)
                if not rest or m.distance < self.ratio * rest[0].distance]
        if not good:
            return None
        qi, ti = np.array(good).T
        keep = np.isfinite(p_xyz[ti, 0])
        qi, ti = qi[keep], ti[keep]
        order = np.lexsort((ti, qi))
        qi, ti = qi[order], ti[order]
        self.last_matches = len(qi)
        if len(qi) < max(self.min_inliers, 6):
            return None
        obj = np.ascontiguousarray(p_xyz[ti])
        img = np.ascontiguousarray(uv[qi])
        ok, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, self.K, None, iterationsCount=self.ransac_iterations,
                                                 reprojectionError=self.reprojection_px, confidence=0.999,
                                                 flags=cv2.SOLVEPNP_EPNP)
        if not ok or inl is None or len(inl) < self.min_inliers:
            return None
        inl = inl.ravel()
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], self.K, None, rvec, tvec)
        self.last_inliers = len(inl)
        T_cur_from_prev = np.eye(4)
        T_cur_from_prev[:3, :3] = cv2.Rodrigues(rvec)[0]
        T_cur_from_prev[:3, 3] = tvec.ravel()
        Tbc = self.T_base_from_cam
        return orthonormalize(Tbc @ _inv(T_cur_from_prev) @ _inv(Tbc))


# --------------------------------------------------------------------------------------------- factory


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


def make_odometry(cfg: "Config", T_init: np.ndarray | None = None, gate_only: bool = False,
                  camera=None) -> Odometry:
    """The odometry of ``cfg.odometry`` over the depth range of :func:`icp_depth_range_m` with the voxel sizes of
    :func:`icp_voxel_sizes_m`; ``camera`` (a :class:`fruittrack.io.Camera`) for ``odometry.seen_points_only``."""
    o = cfg.odometry
    depth_min, max_range = icp_depth_range_m(cfg, gate_only)
    view = None
    if o.seen_points_only and camera is not None:
        view = OdometryView(np.asarray(camera.K, np.float64), int(camera.width), int(camera.height),
                            np.asarray(camera.T_base_from_cam, np.float64), depth_min, max_range)
    voxel, frame_voxel = icp_voxel_sizes_m(cfg, gate_only)
    return Odometry(
        voxel_size_m=voxel,
        frame_voxel_size_m=frame_voxel,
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
        residual=o.residual,
        seed=cfg.seed,
        depth_noise_base_m=o.depth_noise_base_m if o.depth_weighting else 0.0,
        depth_noise_quadratic_per_m=o.depth_noise_quadratic_per_m if o.depth_weighting else 0.0,
        min_eigen_ratio=o.min_eigen_ratio,
        view=view,
    )


def make_feature_motion(cfg: "Config", camera) -> FeatureMotion | None:
    """The feature-based initial guess of ``cfg.odometry.initial_guess == "features"`` (else None) for a
    :class:`fruittrack.io.Camera`. Use: ``delta = fm.estimate(rgb, depth)``; ``guess = odo.last_pose @ delta`` if
    delta is not None else ``odo.predict_next_pose()``; ``odo.register_frame(points, T_guess=guess)``."""
    if cfg.odometry.initial_guess != "features":
        return None
    return FeatureMotion(camera.K, camera.T_base_from_cam, *icp_depth_range_m(cfg))
