"""Fruit counting (seed 002 Sec. 6.2.1, seed 004 Table 2): predicted versus ground-truth number of fruits.

GT count: distinct GT ids in the evaluated masks (the fruits the camera saw), or, without masks, the rows of
``gt_fruits.csv`` with status ``present`` or ``new`` (harvested fruits are gone). Predicted count: rows of the run's
``fruits.csv``, and the confirmed count with at least ``N_min`` observations (seed 002: N_min = 3), or the distinct
predicted ids in the masks when there is no fruits.csv. The relative error is signed, (pred - gt) / gt, as seed
004's "Error" column.

With masks, the track-level breakdown of seed 002's error analysis: each predicted id votes for the GT it was matched
to in most frames; ``missed_fruits`` are GT fruits no predicted id votes for, ``duplicate_tracks`` the extra ids
voting for an already claimed fruit (double counts), ``spurious_tracks`` ids never matched to a fruit. Then
``pred ids in masks = gt_count - missed + duplicates + spurious``.
"""

from __future__ import annotations

import csv
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..errors import InputError
from .detection import FrameMatch, pred_to_gt_mapping
from .frames import FrameInstances

GT_FRUITS_HEADER = ["id", "x", "y", "z", "diameter_m", "color", "status"]
GT_STATUSES = ("present", "new", "harvested")


@dataclass(frozen=True)
class GtFruits:
    ids: np.ndarray
    centers: np.ndarray
    diameter_m: np.ndarray
    status: list


def read_gt_fruits(path: Path) -> GtFruits:
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise InputError(path, f"cannot read ({e.strerror}); expected gt_fruits.csv") from None
    try:
        ids = np.array([int(r["id"]) for r in rows], np.int64)
        centers = np.array([[float(r["x"]), float(r["y"]), float(r["z"])] for r in rows]).reshape(-1, 3)
        diam = np.array([float(r["diameter_m"]) for r in rows])
        status = [r["status"].strip() for r in rows]
    except (KeyError, ValueError, TypeError, AttributeError):
        raise InputError(path, f"expected a CSV with header {','.join(GT_FRUITS_HEADER)}") from None
    bad = sorted(set(status) - set(GT_STATUSES))
    if bad:
        raise InputError(path, f"unknown status {bad[0]!r}; expected one of {', '.join(GT_STATUSES)}")
    return GtFruits(ids, centers, diam, status)


@dataclass(frozen=True)
class CountingResult:
    gt_count: Optional[int]
    gt_source: str  # "masks" | "gt_fruits.csv" | "none"
    gt_count_masks: Optional[int]
    gt_count_fruits_csv: Optional[int]  # present + new
    pred_count: Optional[int]
    pred_source: str  # "fruits.csv" | "masks"
    pred_count_confirmed: Optional[int]  # n_observations >= min_observations (fruits.csv only)
    min_observations: int
    pred_ids_in_masks: Optional[int]
    missed_fruits: Optional[int]
    duplicate_tracks: Optional[int]
    spurious_tracks: Optional[int]

    @staticmethod
    def _err(pred: Optional[int], gt: Optional[int]) -> Optional[float]:
        if pred is None or not gt:
            return None
        return (pred - gt) / gt

    @property
    def relative_error(self) -> Optional[float]:
        return self._err(self.pred_count, self.gt_count)

    @property
    def relative_error_confirmed(self) -> Optional[float]:
        return self._err(self.pred_count_confirmed, self.gt_count)

    def to_dict(self) -> dict:
        return {"gt_count": self.gt_count, "gt_source": self.gt_source, "gt_count_masks": self.gt_count_masks,
                "gt_count_fruits_csv": self.gt_count_fruits_csv, "pred_count": self.pred_count,
                "pred_source": self.pred_source, "pred_count_confirmed": self.pred_count_confirmed,
                "min_observations": self.min_observations, "relative_error": self.relative_error,
                "relative_error_confirmed": self.relative_error_confirmed,
                "pred_ids_in_masks": self.pred_ids_in_masks, "missed_fruits": self.missed_fruits,
                "duplicate_tracks": self.duplicate_tracks, "spurious_tracks": self.spurious_tracks}


def evaluate_counting(frames: Optional[Sequence[FrameInstances]] = None, matches: Optional[Sequence[FrameMatch]] = None,
                      n_observations: Optional[np.ndarray] = None, gt_fruits: Optional[GtFruits] = None,
                      min_observations: int = 3) -> CountingResult:
    """``frames``/``matches``: the evaluated frames and their matches; ``n_observations``: per row of the run's
    fruits.csv; ``gt_fruits``: the session's gt_fruits.csv. Every input is optional."""
    gt_masks = pred_masks = missed = dups = spurious = None
    if frames is not None:
        gt_all = set()
        pred_all = set()
        for f in frames:
            gt_all.update(f.gt_ids.tolist())
            pred_all.update(f.pred_ids.tolist())
        gt_masks, pred_masks = len(gt_all), len(pred_all)
        if matches is not None:
            votes = pred_to_gt_mapping(matches)
            per_gt = Counter(votes.values())
            missed = len(gt_all - set(per_gt))
            dups = sum(n - 1 for n in per_gt.values())
            spurious = len(pred_all - set(votes))
    gt_csv = None
    if gt_fruits is not None:
        gt_csv = sum(s in ("present", "new") for s in gt_fruits.status)
    if gt_masks is not None:
        gt_count, gt_source = gt_masks, "masks"
    elif gt_csv is not None:
        gt_count, gt_source = gt_csv, "gt_fruits.csv"
    else:
        gt_count, gt_source = None, "none"
    if n_observations is not None:
        n_obs = np.asarray(n_observations)
        pred_count, pred_source = int(len(n_obs)), "fruits.csv"
        confirmed = int(np.sum(n_obs >= min_observations))
    else:
        pred_count, pred_source, confirmed = pred_masks, "masks", None
    return CountingResult(gt_count, gt_source, gt_masks, gt_csv, pred_count, pred_source, confirmed,
                          min_observations, pred_masks, missed, dups, spurious)
