"""Small rigid-body, voxel, box and camera helpers. Poses are 4x4 homogeneous matrices named ``T_a_from_b``.

Every stage takes its rotations (:func:`so3_exp`, :func:`orthonormalize`, :func:`rotation_angle`), rigid inverse
(:func:`invert`), voxel keys (:func:`voxel_keys`) and box overlaps (:func:`box_iou`) from here, so that one formula
holds wherever the same quantity is computed.
"""

from __future__ import annotations

import math

import numpy as np

VOXEL_KEY_BITS = 21  # bits per axis of a packed voxel key
VOXEL_KEY_OFFSET = 1 << (VOXEL_KEY_BITS - 1)  # voxel indices in [-2^20, 2^20): +-10 km at 1 cm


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
    """Inverse of a rigid transform, ``[R^T, -R^T t]`` (exact for a rotation; not ``np.linalg.inv``)."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``w (3,)`` by Rodrigues' formula, ``R = I + a [w]x + b [w]x^2``.

    Scalar arithmetic: the ICPs call this once per iteration, on one vector."""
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


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """``T (4,4)`` with its rotation projected onto SO(3) (SVD) and its last row ``(0, 0, 0, 1)``: keeps products of
    many poses rigid (without it the rigidity error of a pose increment doubles with every product)."""
    out = np.array(T, dtype=np.float64, copy=True)
    U, _, Vt = np.linalg.svd(out[:3, :3])
    if np.linalg.det(U @ Vt) < 0:
        U[:, -1] *= -1
    out[:3, :3] = U @ Vt
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def rotation_angle(R: np.ndarray) -> float:
    """Rotation angle in radians of a rotation matrix (the top-left 3x3 block of ``R``), from its trace.

    ``arccos`` loses precision below ~1e-8 rad; :func:`fruittrack.evaluation.trajectory.rotation_angle_deg` (atan2)
    is the accurate one for error metrics."""
    return float(np.arccos(np.clip((np.trace(R[:3, :3]) - 1.0) * 0.5, -1.0, 1.0)))


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply T (4,4) to points (N,3)."""
    return points @ T[:3, :3].T + T[:3, 3]


def rotation_angle_deg(R: np.ndarray) -> float:
    """:func:`rotation_angle` in degrees."""
    return float(np.degrees(rotation_angle(R)))


def voxel_keys(points: np.ndarray, voxel_size_m: float, *, by_reciprocal: bool = False) -> np.ndarray:
    """Integer voxel coordinates ``floor(p / voxel_size_m)`` of ``points (N,3)``, packed into one int64 per point
    (:data:`VOXEL_KEY_BITS` bits per axis; the indices must lie within ``+-2^20``).

    ``by_reciprocal``: ``floor(p * (1 / voxel_size_m))`` instead. The two formulas differ by one voxel for points
    within rounding of a voxel boundary (``0.3 / 0.1`` floors to 2, ``0.3 * (1 / 0.1)`` to 3), so a caller keeps the
    one its outputs were made with: the odometry's local map and frame downsampling (and the registration's
    :func:`fruittrack.alignment.voxelize`) multiply by the reciprocal, the labelled map and the simulator's
    ground-truth map divide."""
    scaled = points * (1.0 / voxel_size_m) if by_reciprocal else points / voxel_size_m
    g = np.floor(scaled).astype(np.int64) + VOXEL_KEY_OFFSET
    return (g[:, 0] << (2 * VOXEL_KEY_BITS)) | (g[:, 1] << VOXEL_KEY_BITS) | g[:, 2]


def box_iou(a_xyxy: np.ndarray, b_xyxy: np.ndarray, empty: str = "zero") -> np.ndarray:
    """IoU matrix ``(len(a), len(b))`` of boxes ``(x1, y1, x2, y2)`` in continuous pixel coordinates.

    Areas are ``(x2 - x1) * (y2 - y1)``, without the "+1 pixel" of inclusive integer boxes (the old PASCAL VOC
    code): that is torchvision's ``box_iou`` (the NMS of YOLO) and TrackEval's ``_calculate_box_ious``, which the
    MOT metrics reproduce. ``empty`` chooses what a zero union gives, the one point where the callers differ on
    purpose:

    * ``"zero"``: the union is floored at 1e-9, so empty boxes overlap nothing (the trackers' gates);
    * ``"nan"``: ``0 / 0 = NaN`` as torchvision, so that in NMS a degenerate box never suppresses another;
    * ``"trackeval"``: TrackEval's guards, an intersection with an empty box (area <= eps) or an empty union is 0
      and the union is then 1 (the MOT and detection metrics).
    """
    a, b = np.asarray(a_xyxy).reshape(-1, 4), np.asarray(b_xyxy).reshape(-1, 4)  # in their own dtype
    if empty == "zero" and (len(a) == 0 or len(b) == 0):
        return np.zeros((len(a), len(b)))
    iw = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    ih = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = iw * ih
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    union = area_a[:, None] + area_b[None, :] - inter
    if empty == "zero":
        return inter / np.maximum(union, 1e-9)
    if empty == "nan":
        with np.errstate(divide="ignore", invalid="ignore"):
            return inter / union
    if empty == "trackeval":
        eps = np.finfo("float").eps
        inter[area_a <= 0 + eps, :] = 0
        inter[:, area_b <= 0 + eps] = 0
        inter[union <= 0 + eps] = 0
        union[union <= 0 + eps] = 1
        return inter / union
    raise ValueError(f"box_iou: empty must be zero, nan or trackeval, got {empty!r}")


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
