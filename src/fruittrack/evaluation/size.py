"""Per-fruit size against the simulator's truth (issue 16): each predicted fruit of a ``map``/``associate`` output
is matched to the ground-truth fruit its masks cover in most frames (:func:`~fruittrack.evaluation.detection.
pred_to_gt_mapping`, one vote per frame), and its ``fruits.csv`` diameter compared with ``gt_fruits.csv``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class SizeErrors:
    """One row per predicted fruit matched to a GT fruit (the GT fruit taken once, by its most-voted prediction)."""

    gt_ids: np.ndarray  # (K,)
    pred_ids: np.ndarray  # (K,)
    gt_diameter_m: np.ndarray  # (K,)
    diameter_m: np.ndarray  # (K,) fruits.csv diameter_m
    n_views: np.ndarray  # (K,) frames that saw the fruit (fruits.csv n_views, else n_observations)
    quality: np.ndarray  # (K,) str ("" for a fruits.csv without the column)

    @property
    def relative_error(self) -> np.ndarray:
        """|d - d_gt| / d_gt per fruit."""
        return np.abs(self.diameter_m - self.gt_diameter_m) / self.gt_diameter_m


def size_errors(gt_dir: Path, pred_dir: Path) -> SizeErrors:
    """Match the fruits of the output ``pred_dir`` to the GT fruits of the simulated session ``gt_dir`` by their
    masks and pair their diameters."""
    from ..outputs import read_map_output
    from .counting import read_gt_fruits
    from .detection import match_frames, pred_to_gt_mapping
    from .frames import load_frame_set

    out = read_map_output(pred_dir)
    frames = load_frame_set(Path(gt_dir) / "instances_masks", out.masks_dir, out.stems)
    votes = match_frames(frames.frames)
    p2g = pred_to_gt_mapping(votes)
    gt = read_gt_fruits(Path(gt_dir) / "gt_fruits.csv")
    gt_d = dict(zip(gt.ids.tolist(), gt.diameter_m))
    f = out.fruits
    views = f.n_views if f.n_views is not None else f.n_observations
    best: dict[int, int] = {}  # gt id -> row of the prediction with most views
    for k, pid in enumerate(f.ids.tolist()):
        g = p2g.get(pid)
        if g is not None and g in gt_d and (g not in best or views[k] > views[best[g]]):
            best[g] = k
    gids = np.array(sorted(best), np.int64)
    rows = np.array([best[g] for g in gids.tolist()], np.int64)
    quality = f.quality[rows] if f.quality is not None else np.full(len(rows), "", dtype=str)
    return SizeErrors(gids, f.ids[rows], np.array([gt_d[g] for g in gids.tolist()]), f.diameter_m[rows],
                      np.asarray(views)[rows], quality)
