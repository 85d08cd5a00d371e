"""Small rigid-body and camera helpers. Poses are 4x4 homogeneous matrices named ``T_a_from_b``."""

from __future__ import annotations

import numpy as np


def quat_xyzw_to_R(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def R_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat()


def make_T(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T


def invert(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply T (4,4) to points (N,3)."""
    return points @ T[:3, :3].T + T[:3, 3]


def rotation_angle_deg(R: np.ndarray) -> float:
    c = (np.trace(R[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def pose_difference(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation angle (deg) of ``inv(A) @ B``: how far apart two poses are."""
    D = invert(A) @ B
    return float(np.linalg.norm(D[:3, 3])), rotation_angle_deg(D[:3, :3])


def backproject(u: np.ndarray, v: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole back-projection of pixels (u right, v down) with depth along the optical axis -> points_cam (N,3)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    z = depth_m.astype(np.float64)
    return np.stack([(u - cx) * z / fx, (v - cy) * z / fy, z], axis=-1)


def project(points_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """points_cam (N,3) -> pixel coordinates (N,2)."""
    z = points_cam[:, 2]
    return np.stack([K[0, 0] * points_cam[:, 0] / z + K[0, 2], K[1, 1] * points_cam[:, 1] / z + K[1, 2]], axis=-1)


def in_view(points_world: np.ndarray, T_world_from_cam: np.ndarray, K: np.ndarray, width: int, height: int,
            depth_min_m: float, depth_max_m: float) -> np.ndarray:
    """``(N,)`` bool: the points ``points_world (N,3)`` a pinhole camera at ``T_world_from_cam`` has inside its image
    and its depth range (occlusion is not checked)."""
    p = transform(invert(T_world_from_cam), np.asarray(points_world, np.float64).reshape(-1, 3))
    ok = (p[:, 2] > depth_min_m) & (p[:, 2] < depth_max_m)
    p[~ok, 2] = 1.0  # not projected: outside the depth range anyway
    uv = project(p, K)
    return ok & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> np.ndarray:
    """Least-squares rigid (optionally similarity) transform T with dst ~ T @ src; src, dst (N,3)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    s = 1.0
    if with_scale:
        var = (xs**2).sum() / len(src)
        s = float(np.trace(np.diag(S) @ D) / var) if var > 0 else 1.0
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = mu_d - s * R @ mu_s
    return T


def stride_offset(frame: int, stride: int) -> tuple[int, int]:
    """Pixel offset ``(du, dv)`` in ``[0, stride)^2`` of frame ``frame``'s sampling grid: the additive R2
    low-discrepancy sequence (Roberts 2018), so that over a few frames the offsets cover the stride cell evenly.

    A grid fixed to the image moves with the camera: ICP against a map built from the same grid is pulled towards
    zero image motion, i.e. reads part of a sideways translation as a rotation (on the simulated row, with depth to
    1.5 m, the heading error grows by 0.2 deg per frame). A moving grid samples the scene, not the image."""
    if stride <= 1:
        return 0, 0
    a1, a2 = 0.7548776662466927, 0.5698402909980532  # 1/phi2, 1/phi2^2 (phi2: the plastic number)
    return int((frame * a1) % 1.0 * stride), int((frame * a2) % 1.0 * stride)


def depth_to_points(depth_m: np.ndarray, K: np.ndarray, T_base_from_cam: np.ndarray, stride: int = 1,
                    depth_min_m: float = 0.0, depth_max_m: float = np.inf,
                    offset: tuple[int, int] = (0, 0)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Back-project every ``stride``-th pixel, starting at pixel ``offset = (u0, v0)``, whose depth lies strictly
    inside (depth_min_m, depth_max_m).

    Returns ``points_base (N,3)``, and the pixel rows ``v (N,)`` and columns ``u (N,)`` they came from, so colours
    and labels can be gathered with ``image[v, u]``. The gate is exclusive as in the reference (Mapping.cpp).
    """
    u0, v0 = offset
    sub = depth_m[v0::stride, u0::stride]
    valid = (sub > depth_min_m) & (sub < depth_max_m) & np.isfinite(sub)
    vs, us = np.nonzero(valid)
    vs, us = vs * stride + v0, us * stride + u0
    pts_cam = backproject(us.astype(np.float64), vs.astype(np.float64), depth_m[vs, us], K)
    return transform(T_base_from_cam, pts_cam), vs, us
