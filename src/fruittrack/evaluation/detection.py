"""Lobefaro et al. 2025, Table III (per-frame detection, intra-session association) and Table IV (inter-session
association).

Matching a frame (:func:`match_frame`), as the authors' code's ``run_semantic_evaluation``:

1. every predicted instance is given the GT instance it overlaps most, by pixels;
2. a prediction whose pixels on background are at least its overlap with that GT lies mostly on background and is a
   false positive (ties go to background, as the authors' code's argmax over ``gt*1000+pred`` does). This holds for
   the inter-session evaluation too: the authors' inter-session code drops the background guard and counts such a
   prediction as a TP, a defect not copied here;
3. per GT only the best-overlapping prediction is kept (ties: the lower predicted id). Further predictions on that
   GT are *duplicates*: with ``duplicates="fp"`` (default) they count as false positives, as extra instances that
   are not in the ground truth; ``"ignore"`` drops them silently like the authors' code. A duplicate is not
   re-assigned to its second-best GT (neither is it in the authors' code);
4. TP = matched GT instances, FN = GT instances of the frame - TP.

Ratios are ``None`` when undefined (0/0); the report prints them as a dash, as the paper does for a failure.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from typing import Iterable, Literal, Optional, Sequence

import numpy as np

from .frames import FrameInstances

Duplicates = Literal["fp", "ignore"]


def _ratio(num: float, den: float) -> Optional[float]:
    return float(num) / float(den) if den > 0 else None


@dataclass(frozen=True)
class FrameMatch:
    """One frame matched: ``gt_ids[k]`` is detected by ``pred_ids[k]``."""

    gt_ids: np.ndarray  # (M,) matched GT ids
    pred_ids: np.ndarray  # (M,) their predicted ids
    n_gt: int
    n_pred: int
    fp_background: int  # predictions lying mostly on background
    duplicates: int  # further predictions on an already matched GT
    fp: int  # false positives under the duplicate rule
    duplicates_rule: str = "fp"

    @property
    def tp(self) -> int:
        return len(self.gt_ids)

    @property
    def fn(self) -> int:
        return self.n_gt - len(self.gt_ids)


def match_frame(frame: FrameInstances, duplicates: Duplicates = "fp") -> FrameMatch:
    if duplicates not in ("fp", "ignore"):
        raise ValueError(f"duplicates must be 'fp' or 'ignore', got {duplicates!r}")
    n_gt, n_pred = len(frame.gt_ids), len(frame.pred_ids)
    best: dict[int, tuple[int, int]] = {}  # gt index -> (overlap, pred index)
    on_background = dups = 0
    for j in range(n_pred):
        if n_gt:
            i = int(np.argmax(frame.overlap[:, j]))
            ov = int(frame.overlap[i, j])
        else:
            i, ov = -1, 0
        if ov == 0 or ov <= frame.pred_background[j]:
            on_background += 1
            continue
        if i in best:
            dups += 1
            if ov > best[i][0]:  # ascending pred ids: on a tie the lower id stays
                best[i] = (ov, j)
        else:
            best[i] = (ov, j)
    gi = np.array(sorted(best), dtype=np.int64)
    pj = np.array([best[i][1] for i in gi], dtype=np.int64)
    fp = on_background + (dups if duplicates == "fp" else 0)
    return FrameMatch(frame.gt_ids[gi] if len(gi) else np.zeros(0, np.int64),
                      frame.pred_ids[pj] if len(pj) else np.zeros(0, np.int64),
                      n_gt, n_pred, on_background, dups, fp, duplicates)


def match_frames(frames: Iterable[FrameInstances], duplicates: Duplicates = "fp") -> list[FrameMatch]:
    return [match_frame(f, duplicates) for f in frames]


# --------------------------------------------------------------------------------------------- detection


@dataclass(frozen=True)
class DetectionResult:
    """Table III "Detection": Acc = TP/(TP+FP+FN), precision, recall, F1 = 2TP/(2TP+FP+FN), summed over frames."""

    tp: int
    fp: int
    fn: int
    fp_background: int
    duplicates: int
    duplicates_rule: str
    frames: int

    @property
    def accuracy(self) -> Optional[float]:
        return _ratio(self.tp, self.tp + self.fp + self.fn)

    @property
    def precision(self) -> Optional[float]:
        return _ratio(self.tp, self.tp + self.fp)

    @property
    def recall(self) -> Optional[float]:
        return _ratio(self.tp, self.tp + self.fn)

    @property
    def f1(self) -> Optional[float]:
        return _ratio(2 * self.tp, 2 * self.tp + self.fp + self.fn)

    def to_dict(self) -> dict:
        return {"tp": self.tp, "fp": self.fp, "fn": self.fn, "fp_background": self.fp_background,
                "duplicates": self.duplicates, "duplicates_rule": self.duplicates_rule, "frames": self.frames,
                "accuracy": self.accuracy, "precision": self.precision, "recall": self.recall, "f1": self.f1}


def evaluate_detection(matches: Sequence[FrameMatch]) -> DetectionResult:
    rules = {m.duplicates_rule for m in matches}
    if len(rules) > 1:
        raise ValueError("frames were matched with different duplicate rules")
    return DetectionResult(
        tp=sum(m.tp for m in matches), fp=sum(m.fp for m in matches), fn=sum(m.fn for m in matches),
        fp_background=sum(m.fp_background for m in matches), duplicates=sum(m.duplicates for m in matches),
        duplicates_rule=rules.pop() if rules else "fp", frames=len(matches))


# --------------------------------------------------------------------------------------------- association


class _AssociationScores:
    """Recall and F1 of an association count without false positives (Lobefaro et al. 2025, Sec. IV-D:
    F1 = 2TP / (2TP + FN)); ``tp`` and ``fn`` are fields of the result."""

    tp: int
    fn: int

    @property
    def recall(self) -> Optional[float]:
        return _ratio(self.tp, self.tp + self.fn)

    @property
    def f1(self) -> Optional[float]:
        return _ratio(2 * self.tp, 2 * self.tp + self.fn)


@dataclass(frozen=True)
class AssociationResult(_AssociationScores):
    """Table III "Association": per matched detection of a GT fruit matched before (in any earlier frame, so a fruit
    re-seen after a gap counts), TP when its predicted id equals the id last predicted for that fruit, else FN.
    FP is zero by definition (Lobefaro et al. 2025, Sec. IV-D); F1 = 2TP/(2TP+FN)."""

    tp: int
    fn: int

    def to_dict(self) -> dict:
        return {"tp": self.tp, "fn": self.fn, "recall": self.recall, "f1": self.f1}


def evaluate_intra_association(matches: Sequence[FrameMatch]) -> AssociationResult:
    last: dict[int, int] = {}
    tp = fn = 0
    for m in matches:
        for g, p in zip(m.gt_ids.tolist(), m.pred_ids.tolist()):
            if g in last:
                if p == last[g]:
                    tp += 1
                else:
                    fn += 1
            last[g] = p
    return AssociationResult(tp, fn)


def gt_to_pred_mapping(matches: Sequence[FrameMatch]) -> dict[int, int]:
    """GT id -> the predicted id matched to it in most frames (ties: the lowest id); the authors' code's
    gt_mapping.json.

    The mode is taken over the frame matches of :func:`match_frame` (one vote per frame), not over raw pixels.
    """
    votes: dict[int, dict[int, int]] = defaultdict(lambda: defaultdict(int))
    for m in matches:
        for g, p in zip(m.gt_ids.tolist(), m.pred_ids.tolist()):
            votes[g][p] += 1
    return {g: min(v, key=lambda p: (-v[p], p)) for g, v in sorted(votes.items())}


def pred_to_gt_mapping(matches: Sequence[FrameMatch]) -> dict[int, int]:
    """Predicted id -> the GT id it was matched to in most frames (ties: the lowest id); unmatched ids are absent."""
    votes: dict[int, dict[int, int]] = defaultdict(lambda: defaultdict(int))
    for m in matches:
        for g, p in zip(m.gt_ids.tolist(), m.pred_ids.tolist()):
            votes[p][g] += 1
    return {p: min(v, key=lambda g: (-v[g], g)) for p, v in sorted(votes.items())}


@dataclass(frozen=True)
class InterAssociationResult(_AssociationScores):
    """Table IV "Association": for each matched detection in the current session of a GT fruit present in the
    reference mapping (GT id -> predicted id of the reference run), TP if the predicted id equals the reference's,
    else FN. Detections of fruits absent from the mapping (new in this session, or never detected in the reference)
    are ignored and counted in ``ignored``."""

    tp: int
    fn: int
    ignored: int  # matched detections of fruits not in the reference mapping
    reference_fruits: int  # size of the reference mapping
    fruits_evaluated: int  # distinct GT fruits with at least one counted detection
    new_fruits: int  # distinct matched GT fruits absent from the reference mapping

    def to_dict(self) -> dict:
        return {"tp": self.tp, "fn": self.fn, "recall": self.recall, "f1": self.f1, "ignored": self.ignored,
                "reference_fruits": self.reference_fruits, "fruits_evaluated": self.fruits_evaluated,
                "new_fruits": self.new_fruits}


def evaluate_inter_association(matches: Sequence[FrameMatch], reference_mapping: dict[int, int]) -> InterAssociationResult:
    tp = fn = ignored = 0
    counted, new = set(), set()
    for m in matches:
        for g, p in zip(m.gt_ids.tolist(), m.pred_ids.tolist()):
            ref = reference_mapping.get(g)
            if ref is None:
                ignored += 1
                new.add(g)
                continue
            counted.add(g)
            if p == ref:
                tp += 1
            else:
                fn += 1
    return InterAssociationResult(tp, fn, ignored, len(reference_mapping), len(counted), len(new))
