"""Trajectory error against ``gt_poses.txt`` (both world_from_base, one pose per frame), as the authors' code's console
metrics (evo-like definitions):

- ATE: RMSE of the position error after the rigid Umeyama alignment, no scale, of the predicted positions onto the
  GT positions (``fruittrack.geometry.umeyama``).
- ARE: RMSE of the rotation angle error after aligning the orientations by the rotation that best maps the
  predicted onto the GT orientations (chordal L2 mean of ``R_gt R_pred^T``). Not the Umeyama rotation of the
  positions: along a straight row the positions are collinear and leave the rotation about the row free, which
  made ARE arbitrary (up to 180 deg) on a perfect trajectory.
- RPE per frame: error of each consecutive relative motion, ``E_i = (G_i^-1 G_{i+1})^-1 (P_i^-1 P_{i+1})``, its
  translation (m) and rotation angle (deg): RMSE and mean.
- KITTI-style RPE: for segment starts every ``step`` frames and each segment length L (along the GT path), the end is
  the first frame farther than L along the path; translational error ``|t(E)| / L`` (reported in %) and rotational
  ``angle(E) / L`` (deg/m), averaged per length and over all segments.
- With ``with_scale`` (monocular runs, arbitrary scale): the Sim(3) Umeyama alignment (rotation, translation and
  scale; :func:`align_sim3`) instead of the rigid one, and every metric on the predicted poses rescaled by its scale.
- Final drift: the predicted trajectory expressed in the GT frame by the first poses (``G_0 P_0^-1``); drift is the
  error of the last pose, in m, deg and % of the GT path length.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from ..geometry import invert, umeyama


def rotation_angle_deg(R: np.ndarray) -> float:
    """Rotation angle of R, accurate also for tiny angles (atan2 of sine and cosine, not arccos)."""
    R = np.asarray(R)[:3, :3]
    s = 0.5 * np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    c = 0.5 * (np.trace(R) - 1.0)
    return float(np.degrees(np.arctan2(s, c)))


def _project_rotation(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def _rmse(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else 0.0


@dataclass(frozen=True)
class TrajectoryResult:
    frames: int
    path_length_m: float
    ate_rmse_m: float
    ate_mean_m: float
    ate_median_m: float
    ate_max_m: float
    are_rmse_deg: float
    rpe_trans_rmse_m: Optional[float]
    rpe_trans_mean_m: Optional[float]
    rpe_rot_rmse_deg: Optional[float]
    rpe_rot_mean_deg: Optional[float]
    kitti_trans_percent: Optional[float]
    kitti_rot_deg_per_m: Optional[float]
    kitti_segments: dict = field(default_factory=dict)  # "L" -> {"segments", "trans_percent", "rot_deg_per_m"}
    drift_m: float = 0.0
    drift_deg: float = 0.0
    drift_percent: Optional[float] = None
    alignment: str = "se3"  # "se3" (rigid) or "sim3" (with scale)
    scale: float = 1.0  # the Sim(3) scale applied to the predicted translations

    def to_dict(self) -> dict:
        from dataclasses import asdict

        return asdict(self)


def kitti_segment_errors(gt: np.ndarray, pred: np.ndarray, lengths_m: Sequence[float], step: int = 10) -> dict:
    pos = gt[:, :3, 3]
    dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))])
    out = {}
    for L in lengths_m:
        t_err, r_err = [], []
        for i in range(0, len(gt), max(1, int(step))):
            later = np.nonzero(dist > dist[i] + L)[0]
            if len(later) == 0:
                break
            j = int(later[0])
            E = invert(invert(pred[i]) @ pred[j]) @ (invert(gt[i]) @ gt[j])
            t_err.append(np.linalg.norm(E[:3, 3]) / L)
            r_err.append(rotation_angle_deg(E[:3, :3]) / L)
        if t_err:
            out[f"{L:g}"] = {"segments": len(t_err), "trans_percent": 100.0 * float(np.mean(t_err)),
                             "rot_deg_per_m": float(np.mean(r_err)), "_t": t_err, "_r": r_err}
    return out


def align_sim3(pred_positions: np.ndarray, gt_positions: np.ndarray) -> tuple[float, np.ndarray]:
    """Umeyama (1991) similarity alignment of predicted onto GT positions (N,3): (scale s, 4x4 T) with
    ``gt ~ T @ pred`` where T's rotation block is s R. A pure function."""
    T = umeyama(np.asarray(pred_positions, float), np.asarray(gt_positions, float), with_scale=True)
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    return s, T


def evaluate_trajectory(gt: np.ndarray, pred: np.ndarray, segment_lengths_m: Sequence[float] = (1, 2, 5, 10, 20),
                        step_frames: int = 10, with_scale: bool = False) -> TrajectoryResult:
    """``gt``, ``pred``: (F,4,4) world_from_base for the same frames (F >= 2). ``with_scale``: Sim(3) alignment."""
    gt, pred = np.asarray(gt, float), np.asarray(pred, float)
    scale = 1.0
    if with_scale and gt.shape == pred.shape and len(gt) >= 2:
        scale, _ = align_sim3(pred[:, :3, 3], gt[:, :3, 3])
        if not np.isfinite(scale) or scale <= 0:
            scale = 1.0
        pred = pred.copy()
        pred[:, :3, 3] *= scale
    if gt.shape != pred.shape or gt.ndim != 3 or gt.shape[1:] != (4, 4):
        raise ValueError(f"expected two (F,4,4) pose arrays of the same length, got {gt.shape} and {pred.shape}")
    if len(gt) < 2:
        raise ValueError("need at least 2 poses")
    n = len(gt)
    T = umeyama(pred[:, :3, 3], gt[:, :3, 3], with_scale=False)
    aligned = T[None] @ pred
    ate = np.linalg.norm(aligned[:, :3, 3] - gt[:, :3, 3], axis=1)
    R_align = _project_rotation(np.einsum("kij,klj->il", gt[:, :3, :3], pred[:, :3, :3]))
    are = np.array([rotation_angle_deg(gt[k, :3, :3].T @ R_align @ pred[k, :3, :3]) for k in range(n)])
    rel_t, rel_r = [], []
    for k in range(n - 1):
        E = invert(invert(gt[k]) @ gt[k + 1]) @ (invert(pred[k]) @ pred[k + 1])
        rel_t.append(np.linalg.norm(E[:3, 3]))
        rel_r.append(rotation_angle_deg(E[:3, :3]))
    rel_t, rel_r = np.array(rel_t), np.array(rel_r)
    seg = kitti_segment_errors(gt, pred, segment_lengths_m, step_frames)
    all_t = [v for s in seg.values() for v in s.pop("_t")]
    all_r = [v for s in seg.values() for v in s.pop("_r")]
    path = float(np.sum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)))
    first = gt[0] @ invert(pred[0])
    E_last = invert(gt[-1]) @ (first @ pred[-1])
    drift_m = float(np.linalg.norm(E_last[:3, 3]))
    return TrajectoryResult(
        frames=n, path_length_m=path,
        ate_rmse_m=_rmse(ate), ate_mean_m=float(np.mean(ate)), ate_median_m=float(np.median(ate)),
        ate_max_m=float(np.max(ate)), are_rmse_deg=_rmse(are),
        rpe_trans_rmse_m=_rmse(rel_t), rpe_trans_mean_m=float(np.mean(rel_t)),
        rpe_rot_rmse_deg=_rmse(rel_r), rpe_rot_mean_deg=float(np.mean(rel_r)),
        kitti_trans_percent=100.0 * float(np.mean(all_t)) if all_t else None,
        kitti_rot_deg_per_m=float(np.mean(all_r)) if all_r else None,
        kitti_segments=seg,
        drift_m=drift_m, drift_deg=rotation_angle_deg(E_last[:3, :3]),
        drift_percent=100.0 * drift_m / path if path > 0 else None,
        alignment="sim3" if with_scale else "se3", scale=float(scale),
    )
