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
    # Each mask's bounding window (rows, cols) where the segmenter knows it (else None: computed on demand).
    windows: list | None = None

    def __len__(self) -> int:
        return len(self.scores)

    def window(self, k: int) -> tuple[slice, slice] | None:
        """The bounding window of mask ``k`` (None when the mask is empty)."""
        return self.windows[k] if self.windows is not None else mask_window(self.masks[k])

    @staticmethod
    def empty(height: int, width: int) -> "Detections":
        return Detections(np.zeros((0, height, width), bool), np.zeros((0, 4), np.float32),
                          np.zeros(0, np.float32), np.zeros(0, np.int32))

    def subset(self, keep: np.ndarray) -> "Detections":
        windows = None if self.windows is None else [self.windows[k] for k in np.arange(len(self))[keep]]
        return Detections(self.masks[keep], self.boxes_xyxy[keep], self.scores[keep], self.classes[keep],
                          self.class_names, windows)


class Segmenter(Protocol):
    def __call__(self, frame: Frame) -> Detections: ...


def mask_window(mask: np.ndarray) -> tuple[slice, slice] | None:
    """The bounding window (rows, cols) of a binary mask (H,W), or None when it is empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    if len(rows) == 0:
        return None
    r = slice(rows[0], rows[-1] + 1)
    cols = np.flatnonzero(mask[r].any(axis=0))  # only the occupied rows: the column reduction is the slow one
    return r, slice(cols[0], cols[-1] + 1)


def mask_windows(masks: np.ndarray) -> list:
    """:func:`mask_window` of every mask of (N,H,W)."""
    return [mask_window(m) for m in masks]


def boxes_from_windows(windows: list) -> np.ndarray:
    """Tight boxes ``xyxy`` (x2, y2 exclusive) of mask windows (zeros for an empty mask)."""
    boxes = np.zeros((len(windows), 4), np.float32)
    for k, sl in enumerate(windows):
        if sl is not None:
            boxes[k] = (sl[1].start, sl[0].start, sl[1].stop, sl[0].stop)
    return boxes


def detections_from_label_image(labels: np.ndarray, min_pixels: int = 1) -> tuple[Detections, np.ndarray]:
    """Instance-id image (H,W) -> Detections (score 1) and the ids of each detection, in increasing order.

    Ids and their bounding windows come from the labelled pixels alone, and each mask is filled inside its window
    only: an instance covers a small part of the frame, so comparing the whole image once per id would cost most
    of the time."""
    lab = np.asarray(labels)
    h, w = lab.shape
    ys, xs = np.nonzero(lab > 0)
    order = np.argsort(lab[ys, xs], kind="stable")
    ys, xs = ys[order], xs[order]
    vals = lab[ys, xs]
    if len(vals):
        starts = np.flatnonzero(np.concatenate(([True], vals[1:] != vals[:-1])))
        ids = vals[starts].astype(np.int64)
        y0, y1 = np.minimum.reduceat(ys, starts), np.maximum.reduceat(ys, starts) + 1
        x0, x1 = np.minimum.reduceat(xs, starts), np.maximum.reduceat(xs, starts) + 1
        keep = np.diff(np.append(starts, len(vals))) >= min_pixels
        ids, y0, y1, x0, x1 = ids[keep], y0[keep], y1[keep], x0[keep], x1[keep]
    else:
        ids = y0 = y1 = x0 = x1 = np.zeros(0, np.int64)
    masks = np.zeros((len(ids), h, w), bool)
    windows = [(slice(int(y0[k]), int(y1[k])), slice(int(x0[k]), int(x1[k]))) for k in range(len(ids))]
    for k, i in enumerate(ids):
        masks[k][windows[k]] = lab[windows[k]] == i
    det = Detections(masks, boxes_from_windows(windows), np.ones(len(ids), np.float32), np.zeros(len(ids), np.int32),
                     windows=windows)
    return det, ids
