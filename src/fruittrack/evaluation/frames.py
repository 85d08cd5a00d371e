"""Per-frame instance statistics of a ground-truth and a predicted instance-id mask, and pairing of mask folders.

Every 2D metric (Table III/IV detection and association, HOTA/CLEAR/Identity, MOTChallenge export) needs only, per
frame, the instance ids, their pixel areas, their bounding boxes and the pixel overlap of every GT with every
prediction. :func:`frame_instances` reduces a pair of masks to that (a few hundred bytes), so a long sequence never
has to sit in memory as images.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..geometry import box_iou

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FrameInstances:
    """Instances of one frame. Ids ascend; 0 (background) is never listed.

    Boxes are ``(x_min, y_min, w, h)`` in 0-based pixel coordinates and include both end pixels
    (``w = x_max - x_min + 1``), so a one-pixel instance has a 1x1 box.
    """

    gt_ids: np.ndarray  # (G,) int64
    gt_areas: np.ndarray  # (G,) pixels
    gt_boxes: np.ndarray  # (G,4) float64
    pred_ids: np.ndarray  # (P,) int64
    pred_areas: np.ndarray  # (P,)
    pred_boxes: np.ndarray  # (P,4) float64
    overlap: np.ndarray  # (G,P) pixels labelled with both
    pred_background: np.ndarray  # (P,) pixels of each prediction on GT background
    ignored_gt: int = 0  # GT instances dropped as ignore regions
    ignored_pred: int = 0  # predictions dropped because they lie mostly on an ignored GT instance

    @staticmethod
    def empty() -> "FrameInstances":
        z = np.zeros(0, np.int64)
        return FrameInstances(z, z, np.zeros((0, 4)), z, z, np.zeros((0, 4)), np.zeros((0, 0), np.int64), z)

    def box_iou(self) -> np.ndarray:
        """(G,P) IoU of the bounding boxes, computed as TrackEval's ``_calculate_box_ious`` (xywh)."""
        return box_iou_xywh(self.gt_boxes, self.pred_boxes)

    def mask_iou(self) -> np.ndarray:
        """(G,P) IoU of the masks."""
        inter = self.overlap.astype(np.float64)
        union = self.gt_areas[:, None] + self.pred_areas[None, :] - inter
        out = np.zeros_like(inter)
        ok = union > 0
        out[ok] = inter[ok] / union[ok]
        return out


def box_iou_xywh(b1: np.ndarray, b2: np.ndarray) -> np.ndarray:
    """IoU matrix of (N,4) and (M,4) ``x, y, w, h`` boxes as TrackEval's ``_calculate_box_ious``: corners
    ``x + w``, no +1 in the IoU (the boxes of :class:`FrameInstances` hold it in ``w, h``), TrackEval's guards for
    empty boxes (:func:`fruittrack.geometry.box_iou`)."""
    b1 = np.asarray(b1, dtype=np.float64).reshape(-1, 4)
    b2 = np.asarray(b2, dtype=np.float64).reshape(-1, 4)
    corners = lambda b: np.stack([b[:, 0], b[:, 1], b[:, 0] + b[:, 2], b[:, 1] + b[:, 3]], axis=1)  # noqa: E731
    return box_iou(corners(b1), corners(b2), empty="trackeval")


def _instances(ids: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if ids.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 4))
    order = np.argsort(ids, kind="stable")
    ids, xs, ys = ids[order], xs[order], ys[order]
    uniq, start, counts = np.unique(ids, return_index=True, return_counts=True)
    x0, x1 = np.minimum.reduceat(xs, start), np.maximum.reduceat(xs, start)
    y0, y1 = np.minimum.reduceat(ys, start), np.maximum.reduceat(ys, start)
    boxes = np.stack([x0, y0, x1 - x0 + 1, y1 - y0 + 1], axis=1).astype(np.float64)
    return uniq.astype(np.int64), counts.astype(np.int64), boxes


def frame_instances(gt: np.ndarray, pred: np.ndarray, ignore_gt=None) -> FrameInstances:
    """Reduce a GT and a predicted instance-id mask of the same shape (0 = background) to :class:`FrameInstances`.

    ``ignore_gt``: GT ids that are ignore regions (e.g. fruits of the row behind, which the paper's pipeline drops by
    its depth gate): they are removed from the GT, and so is every prediction whose largest overlap is with an
    ignored instance and is larger than its pixels on background (it counts as neither TP nor FP). Pixels of a kept
    prediction on an ignored instance count as background.
    """
    gt = np.asarray(gt)
    pred = np.asarray(pred)
    if gt.shape != pred.shape or gt.ndim != 2:
        raise ValueError(f"masks must be 2D and of equal shape, got {gt.shape} and {pred.shape}")
    fg = (gt > 0) | (pred > 0)
    ys, xs = np.nonzero(fg)
    g = gt[ys, xs].astype(np.int64)
    p = pred[ys, xs].astype(np.int64)
    if (g < 0).any() or (p < 0).any():
        raise ValueError("instance ids must be non-negative")
    gsel, psel = g > 0, p > 0
    gt_ids, gt_areas, gt_boxes = _instances(g[gsel], xs[gsel], ys[gsel])
    pred_ids, pred_areas, pred_boxes = _instances(p[psel], xs[psel], ys[psel])
    overlap = np.zeros((len(gt_ids), len(pred_ids)), np.int64)
    both = gsel & psel
    if both.any():
        k = int(p.max()) + 1
        keys, counts = np.unique(g[both] * k + p[both], return_counts=True)
        overlap[np.searchsorted(gt_ids, keys // k), np.searchsorted(pred_ids, keys % k)] = counts
    background = np.zeros(len(pred_ids), np.int64)
    on_bg = psel & ~gsel
    if on_bg.any():
        ids, counts = np.unique(p[on_bg], return_counts=True)
        background[np.searchsorted(pred_ids, ids)] = counts
    out = FrameInstances(gt_ids, gt_areas, gt_boxes, pred_ids, pred_areas, pred_boxes, overlap, background)
    return _drop_ignored(out, ignore_gt) if ignore_gt else out


def _drop_ignored(f: FrameInstances, ignore_gt) -> FrameInstances:
    ig = np.isin(f.gt_ids, np.fromiter(ignore_gt, np.int64))
    if not ig.any():
        return f
    ov_ig = f.overlap[ig].max(axis=0) if len(f.pred_ids) else np.zeros(0, np.int64)
    ov_keep = f.overlap[~ig].max(axis=0) if (~ig).any() and len(f.pred_ids) else np.zeros(len(f.pred_ids), np.int64)
    drop = (ov_ig > ov_keep) & (ov_ig > f.pred_background)
    keep = ~drop
    background = (f.pred_background + f.overlap[ig].sum(axis=0))[keep]
    return FrameInstances(f.gt_ids[~ig], f.gt_areas[~ig], f.gt_boxes[~ig], f.pred_ids[keep], f.pred_areas[keep],
                          f.pred_boxes[keep], f.overlap[~ig][:, keep], background, int(ig.sum()), int(drop.sum()))


# --------------------------------------------------------------------------------------------- folders


def mask_stems(folder: Path) -> list[str]:
    """Sorted stems of the ``*.png`` files in ``folder`` (the frame order of fruittrack.io.Sequence)."""
    return sorted(p.stem for p in Path(folder).iterdir() if p.suffix.lower() == ".png")


@dataclass
class FrameSet:
    """The evaluated frames of a session: GT frames up to the last predicted one, in order."""

    stems: list
    frames: list  # FrameInstances per stem
    shape: tuple  # (H, W)
    missing_pred: list = field(default_factory=list)  # evaluated stems without a predicted mask (no predictions)
    not_evaluated: int = 0  # GT frames after the last predicted frame

    def __len__(self) -> int:
        return len(self.frames)


def load_frame_set(gt_masks: Path, pred_masks: Path, pred_stems: list | None = None,
                   ignore_gt=None) -> FrameSet:
    """Pair ``gt_masks/<stem>.png`` with ``pred_masks/<stem>.png``.

    ``pred_stems`` are the frames the run processed (``map.npz`` ``stems``); by default the predicted PNGs. The
    evaluated frames are the GT frames up to the last processed one: a GT frame in that range without a predicted
    mask counts as a frame with no predictions (logged), GT frames after it (a run with ``max_frames``) are left
    out. A processed frame without a GT mask, unreadable PNGs and size mismatches raise :class:`InputError`.
    ``ignore_gt``: see :func:`frame_instances`.
    """
    from ..io import read_label_png

    gt_masks, pred_masks = Path(gt_masks), Path(pred_masks)
    if not gt_masks.is_dir():
        raise InputError(gt_masks, "missing; expected a folder of ground-truth instance-id PNGs")
    if not pred_masks.is_dir():
        raise InputError(pred_masks, "missing; expected the predicted instance-id PNGs of the run (masks/<stem>.png)")
    gt_stems = mask_stems(gt_masks)
    if not gt_stems:
        raise InputError(gt_masks, "no ground-truth instance-id PNGs (<stem>.png)")
    present = set(mask_stems(pred_masks))
    stems_run = list(pred_stems) if pred_stems is not None and len(pred_stems) else sorted(present)
    if not stems_run:
        raise InputError(pred_masks, "no predicted instance-id PNGs (<stem>.png)")
    gt_index = {s: i for i, s in enumerate(gt_stems)}
    unknown = [s for s in stems_run if s not in gt_index]
    if unknown:
        raise InputError(pred_masks / f"{unknown[0]}.png",
                         f"{len(unknown)} predicted frame(s) have no ground-truth mask in {gt_masks} "
                         "(expected the run of this GT sequence)")
    last = max(gt_index[s] for s in stems_run)
    stems = gt_stems[: last + 1]
    frames, missing, shape = [], [], None
    for stem in stems:
        gpath = gt_masks / f"{stem}.png"
        gt = read_label_png(gpath)
        if shape is None:
            shape = gt.shape
        elif gt.shape != shape:
            raise InputError(gpath, f"expected {shape[1]}x{shape[0]} like the first GT mask, got {gt.shape[1]}x{gt.shape[0]}")
        if stem in present:
            ppath = pred_masks / f"{stem}.png"
            pred = read_label_png(ppath)
            if pred.shape != gt.shape:
                raise InputError(ppath, f"expected {gt.shape[1]}x{gt.shape[0]} like the GT mask {gpath}, "
                                        f"got {pred.shape[1]}x{pred.shape[0]}")
        else:
            missing.append(stem)
            pred = np.zeros_like(gt)
        frames.append(frame_instances(gt, pred, ignore_gt))
    if missing:
        log.warning("%s: %d of %d evaluated frames have no predicted mask; counted as frames without predictions "
                    "(first: %s)", pred_masks, len(missing), len(stems), missing[0])
    not_evaluated = len(gt_stems) - len(stems)
    if not_evaluated:
        log.info("%s: %d GT frames after the last predicted frame %s are not evaluated", gt_masks, not_evaluated,
                 stems[-1])
    return FrameSet(stems, frames, tuple(shape), missing, not_evaluated)
