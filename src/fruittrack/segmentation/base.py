"""The segmenter interface: one call per frame, fruit instances out.

Every segmenter returns :class:`Detections` for a :class:`fruittrack.io.Frame`: binary masks at the image
resolution, boxes ``xyxy`` in pixels, confidence scores and class indices. Ids of the input (for the ``masks``
segmenter) are never used for tracking.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ..io import Frame


@dataclass
class Detections:
    masks: np.ndarray  # (N,H,W) bool
    boxes_xyxy: np.ndarray  # (N,4) float32, pixels, x2/y2 exclusive
    scores: np.ndarray  # (N,) float32
    classes: np.ndarray  # (N,) int32
    class_names: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.scores)

    @staticmethod
    def empty(height: int, width: int) -> "Detections":
        return Detections(np.zeros((0, height, width), bool), np.zeros((0, 4), np.float32),
                          np.zeros(0, np.float32), np.zeros(0, np.int32))

    def subset(self, keep: np.ndarray) -> "Detections":
        return Detections(self.masks[keep], self.boxes_xyxy[keep], self.scores[keep], self.classes[keep],
                          self.class_names)


class Segmenter(Protocol):
    def __call__(self, frame: Frame) -> Detections: ...


def boxes_from_masks(masks: np.ndarray) -> np.ndarray:
    """Tight boxes ``xyxy`` (x2, y2 exclusive) of binary masks (N,H,W)."""
    boxes = np.zeros((len(masks), 4), np.float32)
    for k, m in enumerate(masks):
        ys = np.flatnonzero(m.any(axis=1))
        xs = np.flatnonzero(m.any(axis=0))
        if len(xs):
            boxes[k] = (xs[0], ys[0], xs[-1] + 1, ys[-1] + 1)
    return boxes


def detections_from_label_image(labels: np.ndarray, min_pixels: int = 1) -> tuple[Detections, np.ndarray]:
    """Instance-id image (H,W) -> Detections (score 1) and the ids of each detection, in increasing order."""
    ids = np.unique(labels)
    ids = ids[ids > 0]
    masks = labels[None, :, :] == ids[:, None, None]
    if min_pixels > 1 and len(ids):
        keep = masks.reshape(len(ids), -1).sum(1) >= min_pixels
        ids, masks = ids[keep], masks[keep]
    det = Detections(masks, boxes_from_masks(masks), np.ones(len(ids), np.float32), np.zeros(len(ids), np.int32))
    return det, ids
