"""Greedy non-maximum suppression with torchvision's rule, class-aware by Ultralytics' coordinate offset."""

from __future__ import annotations

import numpy as np

MAX_WH = 7680  # class offset of the batched NMS (Ultralytics' max_wh)
MAX_NMS = 30000  # most candidates passed to NMS (Ultralytics' max_nms)


def box_iou_one_to_many(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one ``xyxy`` box with many as torchvision computes it (on purpose: the NMS must suppress exactly
    what Ultralytics' torchvision call suppresses; no +1 pixel, a zero union gives NaN)."""
    from ...geometry import box_iou

    return box_iou(box[None], boxes, empty="nan")[0]


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy NMS with torchvision's semantics: visit boxes by decreasing score (ties: original order), keep a box
    unless a kept box overlaps it with IoU ``> iou_threshold``. Returns kept indices, highest score first."""
    order = np.argsort(-scores, kind="stable")
    boxes = boxes.astype(np.float64, copy=False)
    keep = []
    while order.size:
        i = order[0]
        keep.append(i)
        if order.size == 1:
            break
        iou = box_iou_one_to_many(boxes[i], boxes[order[1:]])
        order = order[1:][~(iou > iou_threshold)]  # NaN IoU (degenerate boxes) never suppresses
    return np.asarray(keep, dtype=np.int64)


def batched_nms(boxes: np.ndarray, scores: np.ndarray, classes: np.ndarray, iou_threshold: float,
                max_wh: float = MAX_WH) -> np.ndarray:
    """Class-aware NMS by the coordinate-offset trick of Ultralytics (``boxes + class * max_wh``)."""
    if len(boxes) == 0:
        return np.zeros(0, np.int64)
    offset = classes.astype(np.float64)[:, None] * max_wh
    return nms(boxes.astype(np.float64) + offset, scores, iou_threshold)
