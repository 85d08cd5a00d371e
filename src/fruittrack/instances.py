"""From detections to fruit observations in 3D (Lobefaro et al. 2025, Sec. III-B): :class:`FrameObservations`.

Rules, in the paper's order:
1. depth gate: an instance is kept only if the mean depth of its mask (valid pixels) lies inside the gate, so
   fruits of the rows behind are dropped;
2. centroid: the bounding-box centre pixel back-projected with its depth; where that pixel has no valid depth or
   is not on the mask (a leaf in front, a hole), the mask's median depth is used instead;
3. optionally (``centroid="center"``, not in the paper) that surface point is moved one estimated radius further
   along the viewing ray, to the centre of a round fruit: the estimate then does not depend on the viewpoint,
   which matters when the same fruit is compared across sessions;
4. size: the silhouette diameter w = sqrt(box width * box height) in pixels at the fruit's depth, corrected for
   the front surface being nearer than the centre of a sphere: d = w z / (f - w/2). The geometric mean of the
   sides is less sensitive than either side to a mask that bleeds along one direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import backproject, transform
from .segmentation.base import Detections, mask_window


@dataclass
class FrameObservations:
    """What a tracker sees of one frame: K detections that passed the depth gate (:func:`observe_instances`)."""

    frame_index: int
    centroids_world: np.ndarray  # (K,3)
    boxes_xyxy: np.ndarray  # (K,4)
    masks: np.ndarray  # (K,H,W) bool
    diameters_m: np.ndarray  # (K,) size estimate per detection, nan if unknown
    touches_border: np.ndarray  # (K,) bool: box touches the image border (partial view)
    T_world_from_base: np.ndarray | None = None  # (4,4) pose of the frame
    colors_rgb: np.ndarray | None = None  # (K,3) mean colour of each mask
    windows: list | None = None  # K (rows, cols) slices: each mask's bounding window

    def __len__(self) -> int:
        return len(self.centroids_world)


def observe_instances(det: Detections, depth_m: np.ndarray, K: np.ndarray, T_world_from_base: np.ndarray,
                      T_base_from_cam: np.ndarray, frame_index: int, depth_min_m: float, depth_max_m: float,
                      centroid: str = "surface", rgb: np.ndarray | None = None,
                      border_px: int = 2) -> tuple[FrameObservations, np.ndarray]:
    """Detections of one frame -> (observations of the kept instances, indices of the kept detections)."""
    h, w = depth_m.shape
    T_world_from_cam = T_world_from_base @ T_base_from_cam
    keep, cents, diams, border, colors, windows = [], [], [], [], [], []
    f = 0.5 * (K[0, 0] + K[1, 1])
    for k in range(len(det)):
        sl = det.window(k)
        if sl is None:
            continue
        m = det.masks[k][sl]  # work inside the mask's own bounding window: masks are small, frames are not
        d = depth_m[sl][m]
        d = d[(d > 0) & np.isfinite(d)]
        if len(d) == 0:
            continue
        mean_d = float(d.mean())
        if not (depth_min_m < mean_d < depth_max_m):
            continue
        x1, y1, x2, y2 = det.boxes_xyxy[k]
        u = int(np.clip(np.floor((x1 + x2) / 2), 0, w - 1))
        v = int(np.clip(np.floor((y1 + y2) / 2), 0, h - 1))
        z = float(depth_m[v, u])
        if not (det.masks[k][v, u] and depth_min_m < z < depth_max_m):
            z = float(np.median(d))
        p_cam = backproject(np.array([float(u)]), np.array([float(v)]), np.array([z]), K)[0]
        side = float(np.sqrt(max(x2 - x1, 0) * max(y2 - y1, 0)))
        diam = side * z / max(f - side / 2, 1.0)
        if centroid == "center":
            p_cam = p_cam * (1.0 + 0.5 * diam / np.linalg.norm(p_cam))
        keep.append(k)
        windows.append(sl)
        cents.append(transform(T_world_from_cam, p_cam[None])[0])
        diams.append(diam)
        if rgb is not None:
            colors.append(rgb[sl][m].mean(axis=0))
        border.append(x1 <= border_px or y1 <= border_px or x2 >= w - border_px or y2 >= h - border_px)
    keep_idx = np.array(keep, dtype=np.int64)
    obs = FrameObservations(
        frame_index,
        np.array(cents, dtype=np.float64).reshape(-1, 3),
        det.boxes_xyxy[keep_idx].reshape(-1, 4),
        det.masks if len(keep_idx) == len(det) else det.masks[keep_idx],  # all kept: no (K,H,W) copy
        np.array(diams, dtype=np.float64),
        np.array(border, dtype=bool),
        T_world_from_base,
        np.array(colors, dtype=np.float64).reshape(-1, 3) if rgb is not None else None,
        windows,
    )
    return obs, keep_idx


def paint_labels(masks: np.ndarray, ids: np.ndarray, scores: np.ndarray | None, shape: tuple[int, int],
                 windows: list | None = None) -> np.ndarray:
    """Instance-id image (H,W) int64: where masks overlap, the more confident detection wins. ``windows``: the
    masks' bounding windows where known (:func:`mask_window`)."""
    out = np.zeros(shape, np.int64)
    order = np.argsort(scores, kind="stable") if scores is not None and len(scores) else range(len(ids))
    for k in order:
        sl = mask_window(masks[k]) if windows is None else windows[k]
        if sl is not None:
            out[sl][masks[k][sl]] = ids[k]
    return out
