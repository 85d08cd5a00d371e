"""Structure from motion for a calibrated monocular camera: two-view initialisation, resection (PnP),
triangulation and bundle adjustment (the CoTracker fruit-tracking paper, Sec. 2.5.1, 2.6 and
2.7; Hartley and Zisserman 2004, chapters 9-12 and 18).

Poses are ``T_cam_from_world (4,4)``; points ``X_world (N,3)``; pixels ``(N,2)``; ``K (3,3)`` the pinhole matrix.
The world frame is the camera frame of the initialisation's first frame and the scale is the length of the
initialisation baseline (1), i.e. arbitrary, until the caller rescales.

Bundle adjustment minimises the reprojection error of every observation over the free poses and points with
``scipy.optimize.least_squares`` (trust-region reflective with an analytic sparse Jacobian: each residual pair depends
on one pose and one point only) and a robust
loss in pixels. It is the same least-squares problem as the factor graph of projective factors that the method
solves with Levenberg-Marquardt (Sec. 2.7, Fig. 2).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Optional

import numpy as np

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------- small geometry


def rotvec_to_R(w: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vectors (...,3) -> rotation matrices (...,3,3)."""
    w = np.asarray(w, np.float64)
    th = np.linalg.norm(w, axis=-1, keepdims=True)
    small = th < 1e-12
    k = np.where(small, 0.0, w / np.where(small, 1.0, th))
    kx, ky, kz = k[..., 0], k[..., 1], k[..., 2]
    Kx = np.zeros(w.shape[:-1] + (3, 3))
    Kx[..., 0, 1], Kx[..., 0, 2], Kx[..., 1, 0] = -kz, ky, kz
    Kx[..., 1, 2], Kx[..., 2, 0], Kx[..., 2, 1] = -kx, -ky, kx
    s, c = np.sin(th)[..., None], np.cos(th)[..., None]
    R = np.eye(3) + s * Kx + (1 - c) * (Kx @ Kx)
    # First order for tiny angles (the formula above is exact but k is undefined at 0).
    Wx = np.zeros(w.shape[:-1] + (3, 3))
    Wx[..., 0, 1], Wx[..., 0, 2], Wx[..., 1, 0] = -w[..., 2], w[..., 1], w[..., 2]
    Wx[..., 1, 2], Wx[..., 2, 0], Wx[..., 2, 1] = -w[..., 0], -w[..., 1], w[..., 0]
    return np.where(small[..., None], np.eye(3) + Wx, R)


def projection_matrix(K: np.ndarray, T_cam_from_world: np.ndarray) -> np.ndarray:
    return K @ T_cam_from_world[:3, :]


def project_points(K: np.ndarray, T_cam_from_world: np.ndarray, X_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N,2) and depths (N,) of world points in one camera."""
    Xc = X_world @ T_cam_from_world[:3, :3].T + T_cam_from_world[:3, 3]
    z = Xc[:, 2]
    zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
    uv = np.stack([K[0, 0] * Xc[:, 0] / zs + K[0, 2], K[1, 1] * Xc[:, 1] / zs + K[1, 2]], axis=1)
    return uv, z


def triangulate(K: np.ndarray, poses: list, pixels: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of one point from M >= 2 views: ``poses`` M T_cam_from_world, ``pixels (M,2)``.

    Pixels are normalised by K first (better conditioned)."""
    Kinv = np.linalg.inv(K)
    xn = (np.c_[pixels, np.ones(len(pixels))] @ Kinv.T)[:, :2]
    A = []
    for T, (x, y) in zip(poses, xn):
        P = T[:3, :]
        A.append(x * P[2] - P[0])
        A.append(y * P[2] - P[1])
    _, _, Vt = np.linalg.svd(np.asarray(A))
    Xh = Vt[-1]
    if abs(Xh[3]) < 1e-12:
        return np.full(3, np.nan)
    return Xh[:3] / Xh[3]


def ray_angle_deg(poses: list, X: np.ndarray) -> float:
    """Largest angle between the viewing rays of X from the camera centres of ``poses``."""
    centers = np.array([-T[:3, :3].T @ T[:3, 3] for T in poses])
    rays = X[None, :] - centers
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-12)
    cosang = np.clip(rays @ rays.T, -1.0, 1.0)
    return float(np.degrees(np.arccos(cosang.min())))


def sphere_boxes(K: np.ndarray, T_cam_from_world: np.ndarray, center: np.ndarray,
                 radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Bounding boxes ``(F,4)`` xyxy of the image of a sphere in the cameras ``T_cam_from_world (F,4,4)``, and the
    depths ``(F,)`` of its centre. Exact for a pinhole camera (the outline of a sphere off the optical axis is an
    ellipse, wider than ``f r / z``): the left and right sides are the images of the two planes through the optical
    centre that contain the camera's y axis and touch the sphere, at the angles ``atan2(x, z) +- asin(r /
    hypot(x, z))``; the top and bottom likewise about the x axis. A camera inside the sphere is clipped to a
    sphere that just misses it."""
    return _sphere_sides(K, T_cam_from_world, center, radius)[:2]


def _sphere_sides(K: np.ndarray, Ts: np.ndarray, center: np.ndarray, radius: float, jacobian: bool = False):
    """:func:`sphere_boxes`, and with ``jacobian`` also the derivatives ``(F,4,4)`` of the four sides with respect
    to the centre (3) and the log radius."""
    R, Xc = Ts[:, :3, :3], np.einsum("fij,j->fi", Ts[:, :3, :3], center) + Ts[:, :3, 3]
    z = Xc[:, 2]
    sides, derivs = [], []
    for k in (0, 1):
        a, focal, c = Xc[:, k], K[k, k], K[k, 2]
        rho2 = np.maximum(a * a + z * z, 1e-24)
        ratio = radius / np.sqrt(rho2)
        s = np.clip(ratio, 0.0, 0.999)
        axis, half = np.arctan2(a, z), np.arcsin(s)
        lo, hi = axis - half, axis + half
        sides.append((c + focal * np.tan(lo), c + focal * np.tan(hi)))
        if jacobian:
            free = ratio < 0.999
            inv = np.where(free, 1.0 / np.sqrt(1.0 - s * s), 0.0)
            d_axis = (z[:, None] * R[:, k] - a[:, None] * R[:, 2]) / rho2[:, None]
            d_half = (-s * inv / rho2)[:, None] * (a[:, None] * R[:, k] + z[:, None] * R[:, 2])
            d_half_log_r = s * inv
            g_lo, g_hi = focal / np.cos(lo) ** 2, focal / np.cos(hi) ** 2
            derivs.append((np.c_[g_lo[:, None] * (d_axis - d_half), -g_lo * d_half_log_r],
                           np.c_[g_hi[:, None] * (d_axis + d_half), g_hi * d_half_log_r]))
    (u0, u1), (v0, v1) = sides
    S = np.stack([u0, v0, u1, v1], axis=1)
    if not jacobian:
        return S, z, None
    (du0, du1), (dv0, dv1) = derivs
    return S, z, np.stack([du0, dv0, du1, dv1], axis=1)


# Weight of the sphere's image radius (pixels) against the boxes' parts outside its image (pixels) in
# fit_sphere_to_boxes: it only makes the smallest containing sphere the unique optimum; any small weight gives
# the same sphere to a small fraction of a pixel.
_SPHERE_SHRINK_WEIGHT = 0.05


def fit_sphere_to_boxes(K: np.ndarray, T_cam_from_world: np.ndarray, boxes: np.ndarray, X0: np.ndarray,
                        max_evaluations: int = 100) -> Optional[tuple[np.ndarray, float]]:
    """The smallest sphere ``(center (3,), radius)`` whose image's bounding box (:func:`sphere_boxes`) contains
    every box ``(F,4)`` xyxy of one fruit seen from the cameras ``T_cam_from_world (F,4,4)``, from the start
    point ``X0``. A box of any visible part of a fruit lies inside the bounding box of the fruit's image, and the
    boxes of the whole fruit touch it, so the sphere is the fruit's centre and size whatever part of it each box
    shows (unlike a tracked point or a box centre, which lie anywhere on the fruit). Least squares over the
    centre and the log radius: the boxes' parts outside the sphere's image (pixels, zero inside) and a small
    weight on its image radius. None when ``X0`` is behind a camera or the solve leaves the cameras' front."""
    from scipy.optimize import least_squares

    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    z0 = (np.einsum("fij,j->fi", T_cam_from_world[:, :3, :3], X0) + T_cam_from_world[:, :3, 3])[:, 2]
    if len(boxes) == 0 or (z0 <= 0).any():
        return None
    side = np.maximum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
    r0 = max(float(np.max(side * z0)) / (2 * K[0, 0]), 1e-9)

    sign = np.array([1.0, 1.0, -1.0, -1.0])  # the box's parts beyond the left, top, right, bottom sides

    def outside(S):
        return np.c_[S[:, :2] - boxes[:, :2], boxes[:, 2:] - S[:, 2:]]

    def residuals(p):
        S, z, _ = _sphere_sides(K, T_cam_from_world, p[:3], float(np.exp(p[3])))
        radius_px = K[0, 0] * np.exp(p[3]) / np.maximum(z, 1e-9)
        return np.r_[np.maximum(0.0, outside(S)).ravel(), _SPHERE_SHRINK_WEIGHT * radius_px]

    def jacobian(p):
        r = float(np.exp(p[3]))
        S, z, dS = _sphere_sides(K, T_cam_from_world, p[:3], r, jacobian=True)
        J_out = ((outside(S) > 0) * sign)[..., None] * dS
        zs = np.maximum(z, 1e-9)
        J_shrink = _SPHERE_SHRINK_WEIGHT * K[0, 0] * r * np.c_[-T_cam_from_world[:, 2, :3] / zs[:, None] ** 2, 1 / zs]
        return np.vstack([J_out.reshape(-1, 4), J_shrink])

    res = least_squares(residuals, np.r_[X0, np.log(r0)], jac=jacobian, method="trf", max_nfev=max_evaluations)
    X, r = res.x[:3], float(np.exp(res.x[3]))
    if not np.isfinite(res.x).all() or (sphere_boxes(K, T_cam_from_world, X, r)[1] <= r).any():
        return None
    return X, r


# --------------------------------------------------------------------------------------------- init and PnP


@dataclass(frozen=True)
class TwoViewResult:
    T_b_from_a: np.ndarray  # (4,4), |t| = 1
    X_a: np.ndarray  # (N,3) points in camera a (nan where not triangulated)
    inliers: np.ndarray  # (N,) bool: essential-matrix inlier, in front of both cameras, reprojection ok


def two_view_init(K: np.ndarray, px_a: np.ndarray, px_b: np.ndarray, threshold_px: float,
                  confidence: float = 0.999, seed: int = 0) -> Optional[TwoViewResult]:
    """Five-point essential matrix in RANSAC (Nister 2004, OpenCV), pose recovery with the cheirality test,
    triangulation of the inliers (Sec. 2.5.1). None when fewer than 8 correspondences survive."""
    import cv2

    px_a, px_b = np.asarray(px_a, np.float64), np.asarray(px_b, np.float64)
    if len(px_a) < 8:
        return None
    cv2.setRNGSeed(int(seed))
    E, mask = cv2.findEssentialMat(px_a, px_b, K, method=cv2.RANSAC, prob=confidence, threshold=threshold_px)
    if E is None or E.shape != (3, 3):
        return None
    _, R, t, mask2 = cv2.recoverPose(E, px_a, px_b, K, mask=mask.copy())
    inl = (mask2.ravel() > 0)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t.ravel() / max(np.linalg.norm(t), 1e-12)
    X = np.full((len(px_a), 3), np.nan)
    poses = [np.eye(4), T]
    for i in np.flatnonzero(inl):
        X[i] = triangulate(K, poses, np.stack([px_a[i], px_b[i]]))
    ok = inl & np.isfinite(X).all(axis=1)
    for T_ in poses:
        uv, z = project_points(K, T_, np.nan_to_num(X))
        ok &= z > 0
        err = np.linalg.norm(uv - (px_a if T_ is poses[0] else px_b), axis=1)
        ok &= err < 2 * threshold_px
    if ok.sum() < 8:
        return None
    return TwoViewResult(T, X, ok)


def refine_two_view(K: np.ndarray, px_a: np.ndarray, px_b: np.ndarray, res: TwoViewResult, threshold_px: float,
                    max_evaluations: int) -> TwoViewResult:
    """Two-view bundle adjustment of a :func:`two_view_init` result over its inliers (camera a fixed, the baseline
    kept at 1): RANSAC keeps the model of its best minimal sample, this is the least-squares pose and structure of
    all the inliers (the gold standard of Hartley and Zisserman 2004, Sec. 11.4.3; what the method's LM gives the
    first pair, Sec. 2.7). Plain least squares: the inliers are within ``threshold_px`` of a model already, and
    from a model a few pixels off scipy's Huber loss stalls (every residual in its linear part). Inliers that the
    refined model puts behind a camera or beyond ``2 * threshold_px`` leave."""
    idx = np.flatnonzero(res.inliers)
    n = len(idx)
    cam = np.r_[np.zeros(n, int), np.ones(n, int)]
    pt = np.r_[np.arange(n), np.arange(n)]
    ba = bundle_adjust(K, np.array([np.eye(4), res.T_b_from_a]), res.X_a[idx], cam, pt,
                       np.r_[px_a[idx], px_b[idx]], np.array([0]), "linear", 1.0, max_evaluations, (0, 1, 1.0))
    T = ba.poses[1].copy()
    T[:3, 3] /= max(np.linalg.norm(T[:3, 3]), 1e-12)
    X = np.full_like(res.X_a, np.nan)
    X[idx] = ba.points / max(np.linalg.norm(ba.poses[1][:3, 3]), 1e-12)
    ok = res.inliers.copy()
    for T_, px in ((np.eye(4), px_a), (T, px_b)):
        uv, z = project_points(K, T_, np.nan_to_num(X))
        ok &= (z > 0) & (np.linalg.norm(uv - px, axis=1) < 2 * threshold_px)
    return TwoViewResult(T, X, ok)


def solve_pnp(K: np.ndarray, X_world: np.ndarray, pixels: np.ndarray, threshold_px: float, min_inliers: int,
              T_guess: Optional[np.ndarray] = None, seed: int = 0) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """Resection (Sec. 2.6): RANSAC PnP, then Levenberg-Marquardt on the inliers. Returns (T_cam_from_world,
    inlier mask) or None when fewer than ``min_inliers`` points agree."""
    import cv2

    X_world = np.ascontiguousarray(X_world, np.float64)
    pixels = np.ascontiguousarray(pixels, np.float64)
    if len(X_world) < max(min_inliers, 6):
        return None
    cv2.setRNGSeed(int(seed))
    use_guess = T_guess is not None
    rvec = cv2.Rodrigues(T_guess[:3, :3])[0] if use_guess else np.zeros((3, 1))
    tvec = T_guess[:3, 3].reshape(3, 1).copy() if use_guess else np.zeros((3, 1))
    ok, rvec, tvec, inl = cv2.solvePnPRansac(X_world, pixels, K, None, rvec, tvec, useExtrinsicGuess=use_guess,
                                             iterationsCount=200, reprojectionError=float(threshold_px),
                                             confidence=0.999, flags=cv2.SOLVEPNP_ITERATIVE if use_guess
                                             else cv2.SOLVEPNP_EPNP)
    if not ok or inl is None or len(inl) < min_inliers:
        return None
    idx = inl.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(X_world[idx], pixels[idx], K, None, rvec, tvec)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    uv, z = project_points(K, T, X_world)
    mask = (np.linalg.norm(uv - pixels, axis=1) < threshold_px) & (z > 0)
    if mask.sum() < min_inliers:
        return None
    return T, mask


# --------------------------------------------------------------------------------------------- bundle adjustment


@dataclass(frozen=True)
class BAResult:
    poses: np.ndarray  # (C,4,4) T_cam_from_world, fixed ones unchanged
    points: np.ndarray  # (P,3)
    initial_rms_px: float
    final_rms_px: float
    iterations: int
    residuals_px: np.ndarray  # (M,2) final reprojection residuals


def bundle_adjust(K: np.ndarray, poses: np.ndarray, points: np.ndarray, cam_idx: np.ndarray, pt_idx: np.ndarray,
                  pixels: np.ndarray, fixed_cams: np.ndarray, loss: str, loss_scale_px: float, max_evaluations: int,
                  scale_anchor: Optional[tuple[int, int, float]] = None) -> BAResult:
    """Minimise sum rho(|project(pose_c, X_p) - pixel|^2) over the poses not in ``fixed_cams`` and every point.

    ``cam_idx``, ``pt_idx``, ``pixels (M,2)``: one row per observation. Pose updates are local rotation vectors
    (left-multiplied) and translations. ``scale_anchor (c0, c1, d)`` keeps the distance between camera centres c0
    and c1 at d (the gauge of scale when only one camera is fixed).
    """
    from scipy.optimize import least_squares

    poses = np.asarray(poses, np.float64)
    points = np.asarray(points, np.float64)
    C, P, M = len(poses), len(points), len(cam_idx)
    fixed = np.zeros(C, bool)
    fixed[np.asarray(fixed_cams, int)] = True
    free = np.flatnonzero(~fixed)
    slot = np.full(C, -1)
    slot[free] = np.arange(len(free))
    nc = 6 * len(free)
    R0 = poses[:, :3, :3]
    t0 = poses[:, :3, 3]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]

    def unpack(x):
        cam = x[:nc].reshape(-1, 6)
        R, t = R0.copy(), t0.copy()
        if len(free):
            R[free] = rotvec_to_R(cam[:, :3]) @ R0[free]
            t[free] = cam[:, 3:] + t0[free]
        return R, t, x[nc:].reshape(P, 3)

    def residuals(x):
        R, t, X = unpack(x)
        Xc = np.einsum("mij,mj->mi", R[cam_idx], X[pt_idx]) + t[cam_idx]
        z = Xc[:, 2]
        z = np.where(z > 1e-6, z, 1e-6)  # behind the camera: a large, bounded residual
        r = np.empty((M, 2))
        r[:, 0] = fx * Xc[:, 0] / z + cx - pixels[:, 0]
        r[:, 1] = fy * Xc[:, 1] / z + cy - pixels[:, 1]
        r = r.ravel()
        if scale_anchor is not None:
            c0, c1, d = scale_anchor
            cen0, cen1 = -R[c0].T @ t[c0], -R[c1].T @ t[c1]
            r = np.append(r, 100.0 * (np.linalg.norm(cen1 - cen0) - d) / max(d, 1e-9))
        return r

    # Analytic Jacobian (sparse): rows 2m, 2m+1 depend on the 6 parameters of camera cam_idx[m] (if free) and the 3
    # of point pt_idx[m]. The rotation block is the derivative at the current rotation (-[R X]_x), exact at w = 0.
    n_res = 2 * M + (1 if scale_anchor is not None else 0)
    n_par = nc + 3 * P
    cslot = slot[cam_idx]
    freeobs = cslot >= 0

    from scipy.sparse import csr_matrix

    structure: dict = {}  # the sparsity pattern is the same at every call: built once, then only the values move

    def jac(x):
        R, t, X = unpack(x)
        RX = np.einsum("mij,mj->mi", R[cam_idx], X[pt_idx])
        Xc = RX + t[cam_idx]
        z = np.where(Xc[:, 2] > 1e-6, Xc[:, 2], 1e-6)
        # d(u,v)/dXc (M,2,3)
        dp = np.zeros((M, 2, 3))
        dp[:, 0, 0] = fx / z
        dp[:, 0, 2] = -fx * Xc[:, 0] / z**2
        dp[:, 1, 1] = fy / z
        dp[:, 1, 2] = -fy * Xc[:, 1] / z**2
        skew = np.zeros((M, 3, 3))
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -RX[:, 2], RX[:, 1], -RX[:, 0]
        skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = RX[:, 2], -RX[:, 1], RX[:, 0]
        d_rot = -dp @ skew  # (M,2,3)
        d_pt = dp @ R[cam_idx]  # (M,2,3)
        first = not structure
        rows_l, cols_l, vals_l = [], [], []
        r2 = (np.arange(M) * 2)[:, None] + np.arange(2)[None, :] if first else None  # (M,2)
        fm = np.flatnonzero(freeobs)
        if len(fm):
            vals_l.append(np.concatenate([d_rot[fm], dp[fm]], axis=2).ravel())  # (m,2,6)
            if first:
                c6 = 6 * cslot[fm]
                rows_l.append(np.repeat(r2[fm][:, :, None], 6, axis=2).ravel())
                cols_l.append(np.broadcast_to((c6[:, None] + np.arange(6))[:, None, :], (len(fm), 2, 6)).ravel())
        vals_l.append(d_pt.ravel())
        if first:
            p3 = nc + 3 * pt_idx
            rows_l.append(np.repeat(r2[:, :, None], 3, axis=2).ravel())
            cols_l.append(np.broadcast_to((p3[:, None] + np.arange(3))[:, None, :], d_pt.shape).ravel())
        if scale_anchor is not None:
            c0, c1, _ = scale_anchor
            base = residuals(x)[-1]
            for c in (c0, c1):
                if slot[c] < 0:
                    continue
                for k in range(6):
                    xk = x.copy()
                    xk[6 * slot[c] + k] += 1e-7
                    rows_l.append(np.array([2 * M]))
                    cols_l.append(np.array([6 * slot[c] + k]))
                    vals_l.append(np.array([(residuals(xk)[-1] - base) / 1e-7]))
        vals = np.concatenate(vals_l)
        if first:
            rows, cols = np.concatenate(rows_l), np.concatenate(cols_l)
            J = csr_matrix((np.arange(1, len(vals) + 1, dtype=np.float64), (rows, cols)), shape=(n_res, n_par))
            structure["perm"] = J.data.astype(np.int64) - 1  # csr slot -> entry (no entry repeats a slot)
            structure["J"] = J
        J = structure["J"].copy()
        J.data = vals[structure["perm"]]
        return J

    x0 = np.concatenate([np.zeros(nc), points.ravel()])
    r0 = residuals(x0)[: 2 * M]
    res = least_squares(residuals, x0, jac=jac, loss=loss, f_scale=float(loss_scale_px), method="trf",
                        x_scale="jac", max_nfev=int(max_evaluations), xtol=1e-10, ftol=1e-6, tr_solver="lsmr")
    R, t, X = unpack(res.x)
    out = np.tile(np.eye(4), (C, 1, 1))
    out[:, :3, :3], out[:, :3, 3] = R, t
    r1 = res.fun[: 2 * M]
    return BAResult(out, X, float(np.sqrt(np.mean(r0**2))) if M else 0.0,
                    float(np.sqrt(np.mean(r1**2))) if M else 0.0, int(res.nfev), r1.reshape(-1, 2))
