"""Registration of a later session to the reference map (Lobefaro et al. 2025, Sec. III-D), checked all along.

The paper seeds the later session's local map with the reference's stable features and runs its frame-to-map ICP
from the reference's first pose. That couples every frame to whatever the reference holds around it, and much of
it changes between sessions: on a row whose leaves were all drawn anew the later session drifted 7 % of the
distance (ATE 13 cm) while the same odometry without the reference drifted 1.9 % (ATE 3.9 cm; docs/registration.md).
Here the later session is tracked by its own odometry, exactly as ``map`` tracks a first session, in its own
odometry frame, and the reference enters through one transform ``T_ref_from_odom`` (ROS's map -> odom), estimated
from *submaps*, never from a single frame:

1. **Bootstrap.** Odometry alone over the first stretch (``alignment.bootstrap_m`` of travel, enough structure to
   constrain all six degrees of freedom), then that submap is registered to the reference's static anchors, coarse
   to fine with a robust kernel (:func:`register_submap`). The paper's same-start guess is refined first; a search
   over start offsets (:func:`search_alignment`) and, where it helps, FPFH global registration give competing
   hypotheses, and the fruits seen decide among near-equal fits (:func:`fruit_evidence`), else the free space the
   current camera saw through (:func:`free_space_evidence`). The best fit wins; an
   alternative almost as good but elsewhere (a plant spacing along the row) makes the bootstrap *ambiguous*
   (:class:`AmbiguousAlignmentError`): ``pipeline.register_bootstrap`` then grows the submap (up to
   ``alignment.bootstrap_max_m``) and refuses the session only when it stays ambiguous.
2. **Checks along the session.** Every ``check_interval_m`` the last ``submap_length_m`` of the session is
   registered again from the current estimate. A good fit updates ``T_ref_from_odom`` (removing the odometry's
   drift); a poor one is recorded and skipped. After ``max_unregistered_m`` without a good fit the session is
   re-localised by a search around the current estimate, and refused (an :class:`AlignmentError` naming the frame
   range) when that fails too: a lost session is never written as if it were registered.
3. **Health.** Every check (frame, fitness, RMSE, correction, degenerate directions, outcome) and the odometry's
   per-frame fitness and residual go to ``summary.json`` (``registration``).

The robust coarse-to-fine fit is what copes with change: leaves redrawn between sessions fill the canopy with
points that have *some* reference point within a coarse radius, but their residuals scatter in every direction,
while floor, pots, stems, pipes and the structure behind the row agree to the sensor noise. With a Geman-McClure
kernel of the level's voxel size and correspondences only up to three voxels, the fine levels are decided by what
stayed. Directions the anchors do not constrain (a floor and pipes along the row fix nothing along the row) are
detected from the Hessian's spectrum and keep the prior instead of a step (:func:`fruittrack.odometry.solve_constrained`).

Why one long module: the bootstrap, the start-offset search, the fruit evidence and the checks along the session
share the anchor map and the fit types, and read best as one story.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from .errors import AlignmentError, AmbiguousAlignmentError
from .geometry import invert, pose_difference, project, transform

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------- the anchors


class AnchorMap:
    """The reference's static anchors at a few voxel sizes (coarse to fine), each with normals and a k-d tree.

    ``points_world (N,3)``: the reference points that should not change between sessions (see
    ``pipeline.static_anchors``); ``near_points_world``: those of the row itself (inside the fruit gate). Built
    once per ``associate``.
    """

    def __init__(self, points_world: np.ndarray, voxel_sizes_m: tuple[float, ...],
                 near_points_world: np.ndarray | None = None):
        from .alignment import voxelize
        from .odometry import estimate_normals

        pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        self.points = pts[np.isfinite(pts).all(axis=1)]
        self.voxel_sizes_m = tuple(float(v) for v in voxel_sizes_m)
        self.levels: list[tuple[np.ndarray, np.ndarray, cKDTree | None]] = []
        for v in self.voxel_sizes_m:
            p = voxelize(self.points, v) if len(self.points) else np.zeros((0, 3))
            n = estimate_normals(p, p, 3.0 * v, k=12) if len(p) else np.zeros((0, 3))
            self.levels.append((p, n, cKDTree(p) if len(p) else None))
        # the row itself (the anchors inside the fruit gate): a row elsewhere shares the floor, pipes and next row
        near = np.zeros((0, 3)) if near_points_world is None else np.asarray(near_points_world, float).reshape(-1, 3)
        near = voxelize(near, self.voxel_sizes_m[-1]) if len(near) else near
        self.near_tree = cKDTree(near) if len(near) else None

    def __len__(self) -> int:
        return len(self.points)

    def coverage(self, points_world: np.ndarray, radius_m: float) -> float:
        """Fraction of ``points_world`` with an anchor (coarsest level) within ``radius_m``: how much of the place
        the reference knows at all."""
        tree = self.levels[0][2]
        if tree is None or not len(points_world):
            return 0.0
        d, _ = tree.query(points_world, k=1, distance_upper_bound=radius_m)
        return float(np.isfinite(d).mean())


# --------------------------------------------------------------------------------------------- submap fit


@dataclass(frozen=True)
class SubmapFit:
    """A submap registered to the anchors: the transform and how well it fits."""

    T_target_from_source: np.ndarray  # (4,4)
    fitness: float  # fraction of the (finest-voxel) source points within tolerance_m of an anchor
    rmse_m: float  # RMS distance of those inliers
    n_source: int  # source points at the finest level
    degenerate_dims: int  # directions of the last level the anchors did not constrain (kept at the prior)
    tolerance_m: float


def _icp_level(src: np.ndarray, tgt: np.ndarray, tgt_n: np.ndarray, tree: cKDTree, T: np.ndarray, max_dist: float,
               kernel_m: float, iterations: int, min_ratio: float) -> tuple[np.ndarray, int]:
    """Robust point-to-plane ICP (Geman-McClure weights, point-to-point where the anchor has no normal)."""
    from .geometry import orthonormalize, so3_exp
    from .odometry import solve_constrained

    T = T.copy()
    n_degenerate = 0
    k2 = kernel_m * kernel_m
    for _ in range(iterations):
        P = transform(T, src)
        d, j = tree.query(P, k=1, distance_upper_bound=max_dist)
        ok = np.flatnonzero(np.isfinite(d))
        if len(ok) < 12:
            break
        p, q, nrm = P[ok], tgt[j[ok]], tgt_n[j[ok]]
        c = p.mean(axis=0)
        pc = p - c
        r = p - q
        planar = np.einsum("ij,ij->i", nrm, nrm) > 0.5
        # per correspondence a (4,6) block: the plane row [n, pc x n] (zero without a normal) and three point rows
        # [I, -[pc]x], the latter weighted by 1 (no normal) or not at all (a normal: point-to-plane only)
        J = np.zeros((len(ok), 4, 6))
        res = np.zeros((len(ok), 4))
        J[planar, 0, :3] = nrm[planar]
        J[planar, 0, 3:] = np.cross(pc[planar], nrm[planar])
        res[planar, 0] = np.einsum("ij,ij->i", nrm[planar], r[planar])
        pt = ~planar
        x, y, z = pc[pt, 0], pc[pt, 1], pc[pt, 2]
        J[pt, 1, 0] = J[pt, 2, 1] = J[pt, 3, 2] = 1.0
        J[pt, 1, 4], J[pt, 1, 5] = z, -y
        J[pt, 2, 3], J[pt, 2, 5] = -z, x
        J[pt, 3, 3], J[pt, 3, 4] = y, -x
        res[pt, 1:] = r[pt]
        e2 = np.einsum("ij,ij->i", res, res)
        w = np.repeat((k2 / (k2 + e2)) ** 2, 4)
        Jf, rf = J.reshape(-1, 6), res.reshape(-1)
        Jw = Jf * w[:, None]
        H = Jw.T @ Jf
        g = Jw.T @ rf
        length = max(float(np.sqrt(np.mean(np.einsum("ij,ij->i", pc, pc)))), 0.1)
        dx, n_degenerate, _ = solve_constrained(H, g, length, min_ratio)
        if not np.isfinite(dx).all():
            break
        step = np.eye(4)
        step[:3, :3] = so3_exp(dx[3:])
        step[:3, 3] = c + dx[:3] - step[:3, :3] @ c
        T = orthonormalize(step @ T)
        if float(np.linalg.norm(dx[:3]) + length * np.linalg.norm(dx[3:])) < 1e-4:  # 0.1 mm
            break
    return T, n_degenerate


def _sample(points: np.ndarray, voxel_m: float, max_points: int, seed: int) -> np.ndarray:
    """The submap at one level: voxel centroids, at most ``max_points`` of them (a seeded draw; the fit's
    precision does not need more)."""
    from .alignment import voxelize

    if not len(points):
        return points
    v = voxelize(points, voxel_m)
    if len(v) > max_points:
        v = v[np.sort(np.random.default_rng(seed).choice(len(v), max_points, replace=False))]
    return v


def fit_quality(src: np.ndarray, anchors: AnchorMap, T: np.ndarray, tolerance_m: float) -> tuple[float, float]:
    """(fitness, inlier RMSE) of ``src`` moved by ``T`` against the finest anchors."""
    tree = anchors.levels[-1][2]
    if tree is None or not len(src):
        return 0.0, float("inf")
    d, _ = tree.query(transform(T, src), k=1, distance_upper_bound=tolerance_m)
    ok = np.isfinite(d)
    return float(ok.mean()), float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else float("inf")


def structure_fitness(source_points: np.ndarray, anchors: AnchorMap, T: np.ndarray, tolerance_m: float,
                      seed: int = 0) -> float:
    """The fitness of the source points that lie off the anchors' dominant plane (the floor): two unrelated
    places overlap on their floors alone."""
    from .alignment import dominant_plane

    tgt = anchors.levels[-1][0]
    src = _sample(np.asarray(source_points, dtype=np.float64).reshape(-1, 3), anchors.voxel_sizes_m[-1], 3000, seed)
    plane = dominant_plane(tgt, tolerance_m, seed)
    if plane is None or not len(src):
        return fit_quality(src, anchors, T, tolerance_m)[0]
    P = transform(T, src)
    off_src = np.abs(P @ plane[:3] - plane[3]) >= 2 * tolerance_m
    off_tgt = np.abs(tgt @ plane[:3] - plane[3]) >= 2 * tolerance_m
    if off_src.sum() < 12 or off_tgt.sum() < 12:
        return 0.0
    d, _ = cKDTree(tgt[off_tgt]).query(P[off_src], k=1, distance_upper_bound=tolerance_m)
    return float(np.isfinite(d).mean())


def row_fitness(source_points: np.ndarray, near: np.ndarray | None, anchors: AnchorMap, T: np.ndarray,
                tolerance_m: float, seed: int = 0) -> float | None:
    """The fitness of the source points inside the fruit gate (``near``) against the reference's own row, or None
    when either side has none."""
    if near is None or anchors.near_tree is None or not np.any(near):
        return None
    src = _sample(np.asarray(source_points, dtype=np.float64).reshape(-1, 3)[near], anchors.voxel_sizes_m[-1],
                  3000, seed)
    d, _ = anchors.near_tree.query(transform(T, src), k=1, distance_upper_bound=tolerance_m)
    return float(np.isfinite(d).mean())


class SubmapSamples:
    """A submap's points and their sample at each anchor level, drawn once: every hypothesis registers the same
    points (seeded by the level, so a cached sample is the one a fresh draw would give)."""

    def __init__(self, points: np.ndarray, voxel_sizes_m: tuple[float, ...], max_points: int = 3000):
        self.points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        self.voxel_sizes_m = voxel_sizes_m
        self.max_points = max_points
        self._levels: dict = {}

    def level(self, k: int) -> np.ndarray:
        if k not in self._levels:
            self._levels[k] = _sample(self.points, self.voxel_sizes_m[k], self.max_points, k)
        return self._levels[k]


def _samples(source, anchors: AnchorMap) -> SubmapSamples:
    return source if isinstance(source, SubmapSamples) else SubmapSamples(source, anchors.voxel_sizes_m)


def register_submap(source, anchors: AnchorMap, T_guess: np.ndarray, *, first_level: int = 0,
                    iterations: int = 15, min_eigen_ratio: float = 1e-3) -> SubmapFit:
    """Register ``source`` (a submap, ``points (N,3)`` in its odometry frame, or its :class:`SubmapSamples`) to
    ``anchors``, coarse to fine, from ``T_guess`` (anchors' frame from source frame). Correspondences reach three
    voxels of each level and the robust kernel's scale is one voxel; the fitness is measured at 1.5 finest
    voxels.

    The coarsest level widens the basin, but where little of the submap is static (fitness 0.2-0.3: soil, most
    leaves redrawn) its minimum can lie a few degrees off the finer levels' and they do not climb back (a hard
    simulated row: 4.9 deg at fitness 0.233 from the true pose, 0.8 deg at 0.258 without the coarsest level). So
    the refinement from the second level is tried too, and the fit with the higher fitness is kept."""
    samples = _samples(source, anchors)
    fit = _coarse_to_fine(samples, anchors, T_guess, first_level, iterations, min_eigen_ratio)
    if first_level == 0 and len(anchors.levels) > 1:
        finer = _coarse_to_fine(samples, anchors, T_guess, 1, iterations, min_eigen_ratio)
        if finer.fitness > fit.fitness:
            fit = finer
    return fit


def _coarse_to_fine(samples: SubmapSamples, anchors: AnchorMap, T_guess: np.ndarray, first_level: int,
                    iterations: int, min_eigen_ratio: float) -> SubmapFit:
    T = np.asarray(T_guess, dtype=np.float64).copy()
    n_deg = 0
    src = samples.points
    for level in range(first_level, len(anchors.levels)):
        v = anchors.voxel_sizes_m[level]
        tgt, tgt_n, tree = anchors.levels[level]
        if tree is None:
            break
        src = samples.level(level)
        T, n_deg = _icp_level(src, tgt, tgt_n, tree, T, 3.0 * v, v, iterations, min_eigen_ratio)
    tol = 1.5 * anchors.voxel_sizes_m[-1]
    fitness, rmse = fit_quality(src, anchors, T, tol)
    return SubmapFit(T, fitness, rmse, len(src), n_deg, tol)


def _rot_about(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


@dataclass(frozen=True)
class SearchResult:
    """The outcome of :func:`search_alignment`: the chosen fit, where it came from and how unique it is."""

    fit: SubmapFit
    method: str  # "guess", "search" or "global"
    ambiguity: float  # fitness of the best distinct alternative / the chosen fitness (0: none)
    n_hypotheses: int
    alternatives: list = field(default_factory=list)  # (fitness, dt_m, dr_deg) of the best distinct ones
    alternative_transforms: list = field(default_factory=list)  # their (4,4) transforms, same order


def search_alignment(source, anchors: AnchorMap, T_guess: np.ndarray, s: "Settings",
                     guess_margin: float = 0.05, fruits_odom: np.ndarray | None = None,
                     ref_fruits_world: np.ndarray | None = None, fruit_cap_m: float = 0.15,
                     pivot_world: np.ndarray | None = None) -> SearchResult:
    """Hypotheses around ``T_guess`` (offsets on the ground plane within ``s.search_radius_m``, turns about the
    up axis within ``s.search_yaw_deg``), and FPFH global registration, each refined coarse to fine; the best
    fitness wins.

    The guess itself (the paper's same-start assumption, or the current estimate along a session) keeps its place
    unless another hypothesis fits better by more than ``guess_margin`` (relative): a repetitive row offers
    near-equal alternatives, and the prior should decide among equals. ``ambiguity`` is the best fitness of a
    hypothesis more than three finest voxels or 3 degrees away, over the chosen fitness.

    The turns are about ``pivot_world`` (where the robot stands under the guess: its offset is what the radius
    bounds; a turn about the submap's centroid, a metre ahead, would move the robot by more than the radius); None:
    the centroid."""
    samples = _samples(source, anchors)
    v0 = anchors.voxel_sizes_m[0]
    src0 = _sample(samples.points, v0, 500, s.seed)
    if anchors.levels[0][2] is None or len(src0) < 12:
        raise AlignmentError("too few points to register the session to the reference")
    P0 = transform(T_guess, src0)
    pivot = P0.mean(axis=0) if pivot_world is None else np.asarray(pivot_world, dtype=np.float64).reshape(3)
    fruits = None
    if fruits_odom is not None and ref_fruits_world is not None and len(fruits_odom) >= 5 \
            and len(ref_fruits_world) >= 5:  # hypotheses that put the fruits where the reference had them, too
        fruits = (transform(T_guess, np.asarray(fruits_odom, dtype=np.float64).reshape(-1, 3)),
                  cKDTree(np.asarray(ref_fruits_world, dtype=np.float64).reshape(-1, 3)), fruit_cap_m)
    by_overlap, by_fruit, n_hyp = _grid_hypotheses(P0, pivot, anchors, T_guess, s, fruits)
    fits: list[tuple[SubmapFit, str]] = [(register_submap(samples, anchors, T_guess), "guess")]
    sep = (2 * v0, 2 * s.search_yaw_step_deg)
    kept = _distinct(by_overlap, [], 10, *sep)
    kept_f = _distinct(by_fruit, kept, 6, *sep)
    fits += [(register_submap(samples, anchors, T), "search") for T in kept + kept_f]
    if s.global_registration and max(f.fitness for f, _ in fits) < s.min_fitness:
        fits += _global_hypothesis(samples, anchors, s)
    return _choose(fits, T_guess, anchors, guess_margin, n_hyp)


def _grid_hypotheses(P0: np.ndarray, pivot: np.ndarray, anchors: AnchorMap, T_guess: np.ndarray, s: "Settings",
                     fruits: tuple | None) -> tuple[list, list, int]:
    """Score every offset and turn of the search grid by its overlap as it stands (one k-d tree query per turn
    for all shifts), a correlation search: the 20 best transforms per turn, best first, and, with ``fruits``
    (the submap's fruits under the guess, a tree of the reference's, the distance cap), the 10 per turn whose
    fruits lie nearest to the reference's. Only these are refined by ICP."""
    v0, tree0 = anchors.voxel_sizes_m[0], anchors.levels[0][2]
    up = np.zeros(3)
    up[s.up_axis] = 1.0
    e1 = np.eye(3)[(s.up_axis + 1) % 3]
    e2 = np.cross(up, e1)
    radius_m, c = s.search_radius_m, pivot
    steps = np.arange(-radius_m, radius_m + 1e-9, s.search_step_m) if s.search_step_m > 0 else np.zeros(1)
    ab = np.array([(x, y) for x in steps for y in steps if x * x + y * y <= radius_m * radius_m + 1e-9])
    shifts = ab[:, :1] * e1 + ab[:, 1:] * e2  # (S,3)
    yaws = np.radians(np.arange(-s.search_yaw_deg, s.search_yaw_deg + 1e-9, s.search_yaw_step_deg)) \
        if s.search_yaw_step_deg > 0 else np.zeros(1)
    scored, by_fruit = [], []
    for yaw in yaws:
        R = _rot_about(up, float(yaw))
        Q = (P0 - c) @ R.T + c
        d, _ = tree0.query((Q[None, :, :] + shifts[:, None, :]).reshape(-1, 3), k=1,
                           distance_upper_bound=1.5 * v0)
        score = np.isfinite(d).reshape(len(shifts), -1).mean(axis=1)

        def hyp(k: int) -> np.ndarray:
            D = np.eye(4)
            D[:3, :3] = R
            D[:3, 3] = c - R @ c + shifts[k]
            return D @ T_guess

        for k in np.argsort(-score, kind="stable")[:20]:
            scored.append((float(score[k]), float(np.degrees(yaw)), hyp(int(k))))
        if fruits is not None:
            F0, ftree, cap = fruits
            Qf = (F0 - c) @ R.T + c
            df, _ = ftree.query((Qf[None, :, :] + shifts[:, None, :]).reshape(-1, 3), k=1)
            med = np.mean(np.minimum(df, cap).reshape(len(shifts), -1), axis=1)
            for k in np.argsort(med, kind="stable")[:10]:
                by_fruit.append((float(med[k]), float(np.degrees(yaw)), hyp(int(k))))
    scored.sort(key=lambda x: -x[0])
    by_fruit.sort(key=lambda x: x[0])
    return [T for _, _, T in scored], [T for _, _, T in by_fruit], len(shifts) * len(yaws)


def _global_hypothesis(samples: SubmapSamples, anchors: AnchorMap, s: "Settings") -> list:
    """FPFH global registration as one more hypothesis (none when it finds nothing); its own acceptance tests
    are left to the comparison of :func:`_choose`."""
    from .alignment import global_register

    voxel = s.global_voxel_size_m or _adaptive_voxel(samples.points, anchors.points)
    try:
        g = global_register(samples.points, anchors.points, voxel_size_m=voxel, max_iterations=s.ransac_max_iterations,
                            confidence=s.ransac_confidence, seed=s.seed, min_fitness=0.0, max_rmse_m=1.0,
                            max_ambiguity=2.0, min_support=3)
    except AlignmentError as e:
        log.debug("global registration gave no hypothesis: %s", e)
        return []
    return [(register_submap(samples, anchors, g.T_target_from_source, first_level=1), "global")]


def _choose(fits: list, T_guess: np.ndarray, anchors: AnchorMap, guess_margin: float, n_hyp: int) -> SearchResult:
    """The best refined fit (the guess, ``fits[0]``, among near-equals) and how unique it is."""
    guess_fit = fits[0][0]
    best, method = max(fits, key=lambda fm: fm[0].fitness)
    if best.fitness <= guess_fit.fitness * (1.0 + guess_margin):
        best, method = guess_fit, "guess"
    tol_t, tol_r = 3.0 * anchors.voxel_sizes_m[-1], 3.0  # "distinct": beyond what one basin spreads over
    fit_of = {id(f.T_target_from_source): f for f, _ in fits}
    alts = []
    for T in _distinct([f.T_target_from_source for f, _ in fits], [best.T_target_from_source], len(fits),
                       tol_t, tol_r):
        dt, dr = pose_difference(best.T_target_from_source, T)
        alts.append((round(fit_of[id(T)].fitness, 4), round(dt, 3), round(dr, 2), T))
    alts.sort(key=lambda a: -a[0])
    # The guess is the prior (the paper's same-start assumption, or the estimate along a session): among near-equal
    # fits it decides, so only a solution away from it has to be unique to be trusted. A guess whose refinement
    # left its own basin was no prior (the session started elsewhere): then the choice must be unique too.
    moved_t, moved_r = pose_difference(T_guess, best.T_target_from_source)
    prior_holds = method == "guess" and moved_t <= tol_t and moved_r <= tol_r
    ambiguity = alts[0][0] / best.fitness if alts and best.fitness > 0 and not prior_holds else 0.0
    return SearchResult(best, method, float(ambiguity), n_hyp, [a[:3] for a in alts[:5]], [a[3] for a in alts])


def _distinct(poses: list, taken: list, limit: int, min_dt_m: float, min_dr_deg: float) -> list:
    """Up to ``limit`` of ``poses`` (in order) that differ from every pose in ``taken`` and from each other by more
    than ``min_dt_m`` or ``min_dr_deg``: one representative per basin."""
    out: list = []
    for T in poses:
        if len(out) >= limit:
            break
        if all(dt > min_dt_m or dr > min_dr_deg for dt, dr in (pose_difference(T, K) for K in taken + out)):
            out.append(T)
    return out


def _adaptive_voxel(src: np.ndarray, tgt: np.ndarray, want: int = 2000) -> float:
    """A voxel size for FPFH that leaves about ``want`` voxels in the smaller cloud (between 1 and 5 cm): a fixed
    size refuses small overlaps outright."""
    from .alignment import voxelize

    v = 0.05
    while v > 0.01 and min(len(voxelize(src, v)), len(voxelize(tgt, v))) < want:
        v *= 0.7
    return max(v, 0.01)


# --------------------------------------------------------------------------------------------- along the session


@dataclass(frozen=True)
class Settings:
    """The knobs of the bootstrap, the search and :class:`ReferenceTracker`, from ``AlignmentConfig`` (see there for
    where each comes from); built by ``pipeline.registration_settings``."""

    check_interval_m: float
    submap_length_m: float
    max_correction_m: float
    max_correction_deg: float
    max_unregistered_m: float
    min_fitness: float
    min_relative_fitness: float
    min_coverage: float
    search_radius_m: float
    search_yaw_deg: float
    search_step_m: float
    search_yaw_step_deg: float
    max_ambiguity: float
    up_axis: int
    global_registration: bool
    global_voxel_size_m: float | None
    ransac_max_iterations: int
    ransac_confidence: float
    seed: int


def refined_alternatives(res: SearchResult, samples: SubmapSamples, anchors: AnchorMap) -> list[SubmapFit]:
    """``res``'s distinct alternatives refined again from the second level (from their basins, not the coarse
    search's), in their order: the rivals :func:`fruit_evidence` and :func:`free_space_evidence` weigh."""
    first = 1 if len(anchors.levels) > 1 else 0
    return [register_submap(samples, anchors, T, first_level=first) for T in res.alternative_transforms]


def fruit_evidence(res: SearchResult, alternatives: Callable[[], list[SubmapFit]], fruits_odom: np.ndarray | None,
                   ref_fruits_world: np.ndarray | None, rival_share: float, fitness_share: float = 0.75,
                   gate_m: float = 0.1, min_fruits: int = 5) -> tuple[SearchResult, dict]:
    """Among the fits within ``fitness_share`` of the chosen one's geometric fitness (it and every distinct
    hypothesis refined again: ``alternatives()``, :func:`refined_alternatives`), take the one whose fruit
    observations lie nearest the reference's fruits: the median distance to the nearest reference fruit, capped at
    ``gate_m`` (fruits move a few cm between visits, a plant spacing is 25-60 cm). Keeps the geometric choice
    unless another one is better by a third.

    The choice is *resolved* when each rival is ruled out by one of the two cues: its fruits lie farther by half
    again, or its geometric fitness is below ``rival_share`` (``alignment.max_ambiguity``) of the choice's. A
    plant-spacing alias fits the static structure as well but puts the fruits a spacing off; a fit 15 cm off may
    put them nearly as well but fits the structure clearly worse."""
    info = {"observations": 0 if fruits_odom is None else int(len(fruits_odom))}
    if fruits_odom is None or ref_fruits_world is None or len(fruits_odom) < min_fruits or \
            len(ref_fruits_world) < min_fruits:
        return res, info
    tree = cKDTree(np.asarray(ref_fruits_world, dtype=np.float64).reshape(-1, 3))

    def score(T: np.ndarray) -> float:
        d, _ = tree.query(transform(T, fruits_odom), k=1)
        return float(np.median(np.minimum(d, gate_m)))

    chosen = res.fit
    cands = [chosen] + [f for f in alternatives() if f.fitness >= fitness_share * chosen.fitness]
    scores = [score(f.T_target_from_source) for f in cands]
    info["median_distance_m"] = [round(x, 4) for x in scores]
    k = int(np.argmin(scores))
    others = [x for j, x in enumerate(scores) if j != k]
    # the fruits tell the near-equal fits apart: the ambiguity of the geometry is resolved
    rivals = [x for j, x in enumerate(scores) if j != k and cands[j].fitness >= rival_share * cands[k].fitness]
    info["resolved"] = bool(others) and all(scores[k] < (2.0 / 3.0) * x for x in rivals)
    if k and scores[k] < (2.0 / 3.0) * scores[0]:
        info["decided"] = True
        dt, dr = pose_difference(chosen.T_target_from_source, cands[k].T_target_from_source)
        log.info("fruit evidence moved the bootstrap registration by %.3f m / %.2f deg (median fruit distance "
                 "%.3f m instead of %.3f m)", dt, dr, scores[k], scores[0])
        # away from the geometric choice (perhaps the prior) the new one must be unique like any other: its
        # ambiguity is the best other fit over its own, unless the fruits single it out ("resolved")
        others_fit = max(f.fitness for j, f in enumerate(cands) if j != k)
        ambiguity = max(res.ambiguity, others_fit / cands[k].fitness if cands[k].fitness > 0 else float("inf"))
        return SearchResult(cands[k], "fruits", ambiguity, res.n_hypotheses, res.alternatives,
                            res.alternative_transforms), info
    info["decided"] = False
    return res, info


# --------------------------------------------------------------------------------------------- free space


@dataclass(frozen=True)
class DepthViews:
    """Depth images of a submap's frames for :func:`free_space_consistency`: ``T_odom_from_cam (V,4,4)``,
    ``depth_m (V,h,w)`` (every ``stride``-th pixel of the frame; 0 where nothing was measured), the frame's camera
    matrix ``K``, the depth range the ICP trusts and the depth noise sigma(z) = base + quadratic z^2
    (``odometry.*``)."""

    T_odom_from_cam: np.ndarray
    depth_m: np.ndarray
    stride: int
    K: np.ndarray
    depth_min_m: float
    depth_max_m: float
    noise_base_m: float
    noise_quadratic_per_m: float


def free_space_consistency(views: DepthViews, points_ref: np.ndarray, T_ref_from_odom: np.ndarray,
                           tolerance_m: float) -> tuple[float, int]:
    """``(consistency, checked)``: of the reference points ``points_ref (N,3)`` in view of the current frames
    (under ``T_ref_from_odom``), the share the current depth does not see through, and how many were checked.

    A point is seen through where its pixel measured a surface more than ``tolerance_m`` + 3 sigma(z) beyond it,
    and agrees within that margin; a nearer surface (something in front of it: a new leaf) and a pixel without
    depth tell nothing. The submap fitness looks one way (current points with a reference point near them); this
    looks back, along the camera's rays: a plant-spacing alias fits the current points nearly as well as the
    truth, but puts reference structure (the row's first plant, a plant the current session lacks) where the
    current camera saw the floor or the next row behind it (free-space carving, as in volumetric range-image
    fusion: Curless and Levoy 1996). Points on a thin structure's silhouette are seen through under any pose (their
    pixel misses it): the share is below 1 at the truth, and only comparable between poses of one submap."""
    A = np.asarray(points_ref, dtype=np.float64).reshape(-1, 3)
    K, s = views.K, views.stride
    h, w = views.depth_m.shape[1:] if views.depth_m.ndim == 3 else (0, 0)
    through = agree = 0
    for T_odom_from_cam, D in zip(views.T_odom_from_cam, views.depth_m):
        p = transform(invert(T_ref_from_odom @ T_odom_from_cam), A)
        z = p[:, 2]
        k = (z > views.depth_min_m) & (z < views.depth_max_m)
        p, z = p[k], z[k]
        u, v = np.floor(project(p, K) / s + 0.5).astype(np.int64).T  # the nearest pixel of the strided image
        k = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        d, z = D[v[k], u[k]], z[k]
        margin = tolerance_m + 3.0 * (views.noise_base_m + views.noise_quadratic_per_m * z ** 2)
        through += int(np.count_nonzero((d > 0) & (d > z + margin)))
        agree += int(np.count_nonzero(np.abs(d - z) <= margin))
    n = through + agree
    return (1.0 - through / n if n else 1.0), n


def free_space_evidence(res: SearchResult, alternatives: Callable[[], list[SubmapFit]], anchors: AnchorMap,
                        views: DepthViews, rival_share: float, min_checked: int = 500) -> tuple[SearchResult, dict]:
    """Where the fitness and the fruits leave a bootstrap ambiguous, let the current camera's free space decide.
    Among the chosen fit and its rivals (distinct fits whose geometric fitness reaches ``rival_share``,
    ``alignment.max_ambiguity``, of the choice's) the one with the best two-way score, fitness x
    :func:`free_space_consistency`, is taken when every other scores below ``rival_share`` of it: the same margin
    as the one-way ambiguity, now with both directions of the fit. Needs ``min_checked`` points in view; else, or
    when no choice is unique, ``res`` stands (and the caller refuses it)."""
    tol = res.fit.tolerance_m
    A = anchors.levels[-1][0]
    sep = (3.0 * anchors.voxel_sizes_m[-1], 3.0)  # distinct fits, as in _choose
    cands = [res.fit]
    for f in alternatives():
        if f.fitness >= rival_share * res.fit.fitness and \
                _distinct([f.T_target_from_source], [c.T_target_from_source for c in cands], 1, *sep):
            cands.append(f)  # (a rival refined into the basin of one already taken is that one)
    tests = [free_space_consistency(views, A, f.T_target_from_source, tol) for f in cands]
    scores = [f.fitness * c for f, (c, _) in zip(cands, tests)]
    k = int(np.argmax(scores))
    others = [x for j, x in enumerate(scores) if j != k]
    ambiguity = max(others) / scores[k] if others and scores[k] > 0 else (0.0 if not others else float("inf"))
    resolved = bool(others) and tests[k][1] >= min_checked and ambiguity < rival_share
    info = {"candidates": [[round(f.fitness, 4), round(c, 4), n] for f, (c, n) in zip(cands, tests)],
            "chosen": k, "views": int(len(views.T_odom_from_cam)), "ambiguity": round(ambiguity, 3),
            "resolved": resolved}
    if not resolved:
        return res, info
    if k:
        dt, dr = pose_difference(res.fit.T_target_from_source, cands[k].T_target_from_source)
        log.info("free space moved the bootstrap registration by %.3f m / %.2f deg (consistency %.3f instead of "
                 "%.3f)", dt, dr, tests[k][0], tests[0][0])
    return SearchResult(cands[k], "free_space" if k else res.method, ambiguity, res.n_hypotheses, res.alternatives,
                        res.alternative_transforms), info


def bootstrap(submap_odom: np.ndarray, near: np.ndarray | None, anchors: AnchorMap, T_guess: np.ndarray,
              s: Settings, frames: tuple[int, int], where: str, fruits_odom: np.ndarray | None = None,
              ref_fruits_world: np.ndarray | None = None,
              views: DepthViews | None = None) -> tuple[SearchResult, dict]:
    """Register the first submap (odometry frame) to the reference: :func:`search_alignment` from the same-start
    guess. Raises :class:`AlignmentError` (naming the frames) when the best fit is poor or ambiguous, or when the
    row itself (``near (N,)``: the submap's points inside the fruit gate, against the reference's) does not fit:
    another row of the same glasshouse shares floor, pipes and the next row.

    Fruits: where the static structure repeats (pots and stems every plant spacing, leaves redrawn) several fits are
    nearly as good, a plant spacing apart. The fruits seen in the bootstrap frames (``fruits_odom (K,3)``, every
    observation) against the reference's (``ref_fruits_world (M,3)``) decide among them (:func:`fruit_evidence`).
    Where they cannot (fruits moved by half a spacing, or too few seen), the submap's depth images (``views``)
    may: :func:`free_space_evidence`."""
    samples = SubmapSamples(submap_odom, anchors.voxel_sizes_m)
    res = search_alignment(samples, anchors, T_guess, s, fruits_odom=fruits_odom, ref_fruits_world=ref_fruits_world,
                           pivot_world=T_guess[:3, 3])  # the odometry frame's origin: the robot at frame 0
    # the alternatives refined once, when a cue first needs them (the free space only weighs a choice the fruits
    # left in place, so both see the same search result's alternatives)
    alternatives = functools.cache(functools.partial(refined_alternatives, res, samples, anchors))
    res, fruit_info = fruit_evidence(res, alternatives, fruits_odom, ref_fruits_world, s.max_ambiguity)
    log.debug("bootstrap fruit evidence: %s; alternatives %s", fruit_info, res.alternatives)
    ambiguous = res.ambiguity >= s.max_ambiguity and not fruit_info.get("resolved")
    free_info = None
    if ambiguous and views is not None and res.method != "fruits":  # (a choice the fruits moved stays as it is)
        res, free_info = free_space_evidence(res, alternatives, anchors, views, s.max_ambiguity)
        log.debug("bootstrap free-space evidence: %s", free_info)
        ambiguous = not free_info["resolved"]
    f = res.fit
    dt, dr = pose_difference(T_guess, f.T_target_from_source)
    info = {"frames": [frames[0], frames[1]], "points": f.n_source, "method": res.method,
            "fitness": round(f.fitness, 4), "rmse_m": round(f.rmse_m, 5), "ambiguity": round(res.ambiguity, 3),
            "offset_from_guess_m": round(dt, 4), "offset_from_guess_deg": round(dr, 3),
            "degenerate_dims": f.degenerate_dims, "hypotheses": res.n_hypotheses, "alternatives": res.alternatives,
            "fruits": fruit_info, **({} if free_info is None else {"free_space": free_info})}
    log.info("bootstrap registration of frames %d-%d: %s, fitness %.3f, RMSE %.4f m, %.3f m / %.2f deg from the "
             "guess, ambiguity %.2f", frames[0], frames[1], res.method, f.fitness, f.rmse_m, dt, dr, res.ambiguity)
    # a floor aligns whatever stands on it: what stands on it must fit too
    info["structure_fitness"] = round(structure_fitness(submap_odom, anchors, f.T_target_from_source, f.tolerance_m,
                                                        s.seed), 4)
    row = row_fitness(submap_odom, near, anchors, f.T_target_from_source, f.tolerance_m, s.seed)
    info["row_fitness"] = None if row is None else round(row, 4)
    if min(f.fitness, info["structure_fitness"], 1.0 if row is None else row) < s.min_fitness:
        raise AlignmentError(
            f"{where}: frames {frames[0]}-{frames[1]} cannot be registered to the reference: at best "
            f"{100 * f.fitness:.0f}% of their points ({100 * info['structure_fitness']:.0f}% off the floor, "
            f"{100 * (1.0 if row is None else row):.0f}% of the row itself) lie within {100 * f.tolerance_m:.1f} cm "
            f"of its static structure (need {100 * s.min_fitness:.0f}%); not the same row, or the scene changed "
            f"beyond recognition")
    if ambiguous:
        raise AmbiguousAlignmentError(
            f"{where}: frames {frames[0]}-{frames[1]} fit the reference in more than one place (an alternative "
            f"{res.alternatives[0][1]:.2f} m / {res.alternatives[0][2]:.1f} deg away fits "
            f"{100 * res.ambiguity:.0f}% as well, and neither the fruits seen nor what the camera saw through "
            f"tell them apart): a repetitive row; start the session nearer the reference's start or raise "
            f"alignment.bootstrap_max_m")
    return res, info


class ReferenceTracker:
    """Keeps ``T_ref_from_odom`` of a later session right, frame by frame (see the module docstring, step 2).

    :meth:`pose` takes each frame's odometry pose and its ICP source points (base frame) and returns the frame's
    pose in the reference world. Every ``check_interval_m`` of travel the last ``submap_length_m`` is registered to
    the anchors from the current estimate."""

    def __init__(self, anchors: AnchorMap, T_ref_from_odom: np.ndarray, settings: Settings,
                 baseline_fitness: float, where: str):
        self.anchors = anchors
        self.T_ref_from_odom = np.asarray(T_ref_from_odom, dtype=np.float64).copy()
        self.s = settings
        # the scene's own fitness level where the estimate was last known right: the bootstrap's, then each
        # accepted check's (the static share changes along a row; a lost estimate drops at once)
        self.level_fitness = float(baseline_fitness)
        self.where = where
        self._frames: list[tuple[int, np.ndarray, np.ndarray, float]] = []  # (i, T_odom_from_base, points, odo)
        self._travel_m = 0.0
        self._last_check_m = 0.0
        self._last_good_m = 0.0
        self._last_good_frame = 0
        self._last_t: np.ndarray | None = None
        self.checks: list[dict] = []
        self.relocalised = 0

    def pose(self, i: int, T_odom_from_base: np.ndarray, points_base: np.ndarray) -> np.ndarray:
        t = T_odom_from_base[:3, 3]
        if self._last_t is not None:
            self._travel_m += float(np.linalg.norm(t - self._last_t))
        self._last_t = t.copy()
        self._frames.append((i, T_odom_from_base.copy(), np.asarray(points_base, dtype=np.float64), self._travel_m))
        while self._frames and self._frames[0][3] < self._travel_m - self.s.submap_length_m:
            self._frames.pop(0)
        if self._travel_m - self._last_check_m >= self.s.check_interval_m:
            self._last_check_m = self._travel_m
            self._check(i)
        return self.T_ref_from_odom @ T_odom_from_base

    def _need(self) -> float:
        """The fitness a check must reach: ``min_relative_fitness`` of the level where the estimate was last right
        (not of the bootstrap's: on a 6 m row whose leaves were redrawn the static share fell from 0.84 at the start
        to 0.29 at the end, every check right to 4 cm), never below ``min_fitness``."""
        return max(self.s.min_fitness, self.s.min_relative_fitness * self.level_fitness)

    def _submap(self) -> np.ndarray:
        return np.concatenate([transform(T, p) for _, T, p, _ in self._frames]) if self._frames \
            else np.zeros((0, 3))

    def _check(self, i: int) -> None:
        s = self.s
        src = self._submap()
        first = self._frames[0][0] if self._frames else i
        entry = {"frame": int(i), "frames": [int(first), int(i)], "travel_m": round(self._travel_m, 3)}
        coverage = self.anchors.coverage(transform(self.T_ref_from_odom, src), 3.0 * self.anchors.voxel_sizes_m[0])
        entry["coverage"] = round(coverage, 3)
        if coverage < s.min_coverage:  # the reference never saw this place: nothing to check against
            entry["status"] = "outside_reference"
            self._last_good_m = self._travel_m
            self.checks.append(entry)
            return
        fit = register_submap(src, self.anchors, self.T_ref_from_odom, first_level=len(self.anchors.levels) - 2
                              if len(self.anchors.levels) > 1 else 0)
        dt, dr = pose_difference(self.T_ref_from_odom, fit.T_target_from_source)
        entry.update(fitness=round(fit.fitness, 4), rmse_m=round(fit.rmse_m, 5), correction_m=round(dt, 4),
                     correction_deg=round(dr, 3), degenerate_dims=fit.degenerate_dims)
        need = self._need()
        if fit.fitness >= need and dt <= s.max_correction_m and dr <= s.max_correction_deg:
            self.T_ref_from_odom = fit.T_target_from_source
            self.level_fitness = fit.fitness
            entry["status"] = "ok"
            self._last_good_m, self._last_good_frame = self._travel_m, i
        else:
            entry["status"] = "refused"
            log.info("reference check at frame %d refused: fitness %.3f (need %.3f), correction %.3f m / %.2f deg",
                     i, fit.fitness, need, dt, dr)
            if self._travel_m - self._last_good_m > s.max_unregistered_m:
                self._relocalise(i, src, entry)
        self.checks.append(entry)

    def _relocalise(self, i: int, src: np.ndarray, entry: dict) -> None:
        s = self.s
        try:
            here = self.T_ref_from_odom @ self._frames[-1][1] if self._frames else self.T_ref_from_odom
            res = search_alignment(src, self.anchors, self.T_ref_from_odom, s, pivot_world=here[:3, 3])
        except AlignmentError:
            res = None
        need = self._need()
        if res is None or res.fit.fitness < need or res.ambiguity >= s.max_ambiguity:
            fit = "no fit" if res is None else f"best fitness {res.fit.fitness:.2f}, need {need:.2f}; " \
                                                f"ambiguity {res.ambiguity:.2f}"
            raise AlignmentError(
                f"{self.where}: lost the reference from frame {self._last_good_frame} to frame {i} "
                f"({self._travel_m - self._last_good_m:.2f} m without a good fit; re-localisation failed: {fit}); "
                f"the session does not follow the reference row there")
        self.T_ref_from_odom = res.fit.T_target_from_source
        self.level_fitness = res.fit.fitness
        self.relocalised += 1
        entry["status"] = "relocalised"
        entry["fitness"] = round(res.fit.fitness, 4)
        self._last_good_m, self._last_good_frame = self._travel_m, i
        log.warning("re-localised the session on the reference at frame %d (fitness %.3f)", i, res.fit.fitness)

    def health(self) -> dict:
        st = [c["status"] for c in self.checks]
        return {"checks": len(st), "ok": st.count("ok"), "refused": st.count("refused"),
                "relocalised": st.count("relocalised"), "outside_reference": st.count("outside_reference"),
                "check_log": self.checks}
