"""From output0 to the kept detections: candidates of each layout above the confidence threshold, the selection
(top candidates, class-aware NMS, ``max_det``) and the boxes back in original pixels."""

from __future__ import annotations

import numpy as np

from .letterbox import Letterbox
from .nms import MAX_NMS, batched_nms


def xywh2xyxy(xywh: np.ndarray) -> np.ndarray:
    out = np.empty_like(xywh)
    half = xywh[:, 2:4] / 2
    out[:, :2] = xywh[:, :2] - half
    out[:, 2:] = xywh[:, :2] + half
    return out


def decode_candidates(p: np.ndarray, layout: str, nc: int, nm: int, conf: float, class_ids: np.ndarray | None):
    """Candidates of output0 ``p`` (batch removed) with score ``> conf`` (and a class in ``class_ids``): boxes xyxy
    (input px), scores, classes, mask coefficients."""
    if layout == "v8":
        cls_scores = p[4:4 + nc]
        best = cls_scores.max(axis=0)
        idx = np.flatnonzero(best > conf)
        scores = best[idx]
        cls = cls_scores[:, idx].argmax(axis=0)
        xywh = p[:4, idx].T
        coeffs = p[4 + nc:4 + nc + nm, idx].T
        boxes = xywh2xyxy(xywh)
    elif layout == "v5":
        obj = p[:, 4]
        idx = np.flatnonzero(obj > conf)
        cand = p[idx]
        cls_scores = cand[:, 5:5 + nc] * cand[:, 4:5]
        cls = cls_scores.argmax(axis=1)
        scores = cls_scores[np.arange(len(idx)), cls]
        ok = scores > conf
        cand, cls, scores = cand[ok], cls[ok], scores[ok]
        boxes = xywh2xyxy(cand[:, :4])
        coeffs = cand[:, 5 + nc:5 + nc + nm]
    else:  # e2e
        ok = p[:, 4] > conf
        cand = p[ok]
        boxes = cand[:, :4].copy()
        scores = cand[:, 4]
        cls = np.round(cand[:, 5]).astype(np.int64)
        coeffs = cand[:, 6:6 + nm]
    cls = cls.astype(np.int64)
    if class_ids is not None:
        ok = np.isin(cls, class_ids)
        boxes, scores, cls, coeffs = boxes[ok], scores[ok], cls[ok], coeffs[ok]
    return (boxes.astype(np.float32), scores.astype(np.float32), cls,
            np.ascontiguousarray(coeffs, dtype=np.float32).reshape(len(scores), nm))


def select(boxes, scores, cls, coeffs, layout: str, iou_threshold: float, max_det: int):
    """The kept candidates, highest score first: at most MAX_NMS by score, class-aware NMS, ``max_det``; an
    end-to-end model has no NMS."""
    if layout != "e2e":
        if len(scores) > MAX_NMS:
            top = np.argsort(-scores, kind="stable")[:MAX_NMS]
            boxes, scores, cls, coeffs = boxes[top], scores[top], cls[top], coeffs[top]
        keep = batched_nms(boxes, scores, cls, iou_threshold)[:max_det]
    else:
        keep = np.argsort(-scores, kind="stable")[:max_det]
    return boxes[keep], scores[keep], cls[keep], coeffs[keep]


def boxes_to_original(boxes_in: np.ndarray, lb: Letterbox) -> np.ndarray:
    """xyxy boxes in input pixels -> original pixels (pad removed, divided by the gain, clipped), float64."""
    boxes_orig = boxes_in.astype(np.float64).copy()
    boxes_orig[:, [0, 2]] = (boxes_orig[:, [0, 2]] - lb.left) / lb.gain_x
    boxes_orig[:, [1, 3]] = (boxes_orig[:, [1, 3]] - lb.top) / lb.gain_y
    boxes_orig[:, [0, 2]] = boxes_orig[:, [0, 2]].clip(0, lb.orig_w)
    boxes_orig[:, [1, 3]] = boxes_orig[:, [1, 3]].clip(0, lb.orig_h)
    return boxes_orig
