"""Fruit counting (Lee et al., Sec. 6.2.1; the CoTracker fruit-tracking paper, Table 2): predicted versus
ground-truth number of fruits.

GT count: distinct GT ids in the evaluated masks (the fruits the camera saw), or, without masks, the rows of
``gt_fruits.csv`` with status ``present`` or ``new`` (harvested fruits are gone). Predicted count: rows of the run's
``fruits.csv``, and the confirmed count with at least ``N_min`` observations (Lee et al.: N_min = 3), or the distinct
predicted ids in the masks when there is no fruits.csv. The relative error is signed, (pred - gt) / gt, as the
"Error" column of the CoTracker fruit-tracking paper.

With masks, the track-level breakdown of Lee et al.'s error analysis: each predicted id votes for the GT it was matched
to in most frames; ``missed_fruits`` are GT fruits no predicted id votes for, ``duplicate_tracks`` the extra ids
voting for an already claimed fruit (double counts), ``spurious_tracks`` ids never matched to a fruit. Then
``pred ids in masks = gt_count - missed + duplicates + spurious``.

Field counting (:func:`evaluate_field_count`, ``fruittrack eval-count``): the counted fruits of a multi-pass drive
matched in 3D with the countable ground-truth fruits, with Lee et al.'s figures (count error and accuracy,
misses, false positives, double counts within / beyond d_th) and the density MAE per cell (their Fig. 11).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from ..errors import InputError
from ..io import read_csv_rows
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
    rows = read_csv_rows(path, "gt_fruits.csv")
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


# --------------------------------------------------------------------------------------------- field counting
# Lee et al., Sec. 5.3 and 6.2: a run's counted fruits (fruits.csv of `count` or `map`) against the ground truth
# of `simulate-field` (gt_counting.csv, gt_count.json), matched in 3D.


@dataclass(frozen=True)
class FieldCountResult:
    """Counting figures of Lee et al. (Sec. 6.2.1) and the density MAE of Fig. 11.

    Matching: counted fruits and countable GT fruits are paired one-to-one within ``match_radius_m`` (Hungarian
    method, most pairs first, then least total distance); the rest of the counted fruits are paired the same way
    with GT fruits that were seen too briefly to be countable (``ignored``: neither right nor wrong). A counted
    fruit still left is a double count when a countable GT fruit lies within the radius (its match is another
    counted fruit), split by cause as Lee et al.: within d_th of that other counted fruit (association failed
    although within the gate) or beyond it (drift); otherwise it is a false positive. ``misses`` are countable
    GT fruits without a match. count error = (counted - ignored - GT) / GT, signed; accuracy = 1 - |error|; the
    ignored fruits stay out of the density grid too.
    """

    gt_count: int
    pred_count: int
    matched: int
    misses: int
    false_positives: int
    double_counts: int
    double_within_gate: int
    double_beyond_gate: int
    ignored: int
    gate_m: float
    match_radius_m: float
    cell_size_m: float
    density_mae_per_m2: Optional[float]  # cells that hold GT fruits (Lee et al.)
    density_mae_all_cells_per_m2: Optional[float]  # cells holding GT or counted fruits
    cells: tuple = ()  # (i, j, gt_count, pred_count)
    mean_position_error_m: Optional[float] = None

    @property
    def count_error(self) -> Optional[float]:
        return (self.pred_count - self.ignored - self.gt_count) / self.gt_count if self.gt_count else None

    @property
    def accuracy(self) -> Optional[float]:
        e = self.count_error
        return None if e is None else 1.0 - abs(e)

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in ("gt_count", "pred_count", "matched", "misses", "false_positives",
                                            "double_counts", "double_within_gate", "double_beyond_gate", "ignored",
                                            "gate_m", "match_radius_m", "cell_size_m", "density_mae_per_m2",
                                            "density_mae_all_cells_per_m2", "mean_position_error_m")}
        d["count_error"] = self.count_error
        d["accuracy"] = self.accuracy
        d["cells"] = [list(c) for c in self.cells]
        return d

    def to_markdown(self) -> str:
        def pct(v):
            return "-" if v is None else f"{100 * v:+.2f} %"

        def num(v, f="{:.3f}"):
            return "-" if v is None else f.format(v)

        rows = [("GT fruits (countable)", self.gt_count), ("counted", self.pred_count),
                ("  of them on GT fruits seen too briefly (ignored)", self.ignored),
                ("count error (without the ignored)", pct(self.count_error)),
                ("accuracy", "-" if self.accuracy is None else f"{100 * self.accuracy:.2f} %"),
                ("matched", self.matched), ("misses", self.misses), ("false positives", self.false_positives),
                ("double counts", self.double_counts),
                (f"  within d_th ({self.gate_m:.3f} m)", self.double_within_gate),
                ("  beyond d_th", self.double_beyond_gate),
                (f"density MAE, cells with GT fruits ({self.cell_size_m:g} m cells)",
                 num(self.density_mae_per_m2, "{:.3f} fruits/m^2")),
                ("density MAE, all cells", num(self.density_mae_all_cells_per_m2, "{:.3f} fruits/m^2")),
                ("mean position error of matches", num(self.mean_position_error_m, "{:.3f} m"))]
        w = max(len(r[0]) for r in rows)
        return "\n".join(["| metric | value |", "|---|---|"] + [f"| {a:<{w}} | {b} |" for a, b in rows]) + "\n"


def _hungarian(dist: np.ndarray, radius: float) -> list[tuple[int, int]]:
    from scipy.optimize import linear_sum_assignment

    if dist.size == 0:
        return []
    big = 1e6
    cost = np.where(dist <= radius, dist, big)
    r, c = linear_sum_assignment(cost)
    return [(int(a), int(b)) for a, b in zip(r, c) if cost[a, b] < big]


def evaluate_field_count(gt_positions: np.ndarray, pred_positions: np.ndarray, gate_m: float, match_radius_m: float,
                         cell_size_m: float = 2.0, up_axis: int = 2,
                         ignore_positions: Optional[np.ndarray] = None) -> FieldCountResult:
    """See :class:`FieldCountResult`. ``gt_positions (G,3)`` countable GT fruits, ``pred_positions (P,3)``,
    ``ignore_positions (I,3)`` GT fruits too briefly seen to count."""
    from ..counting.density import density_grid
    from ..tracking import pairwise_distances

    gt = np.asarray(gt_positions, np.float64).reshape(-1, 3)
    pred = np.asarray(pred_positions, np.float64).reshape(-1, 3)
    ign = np.zeros((0, 3)) if ignore_positions is None else np.asarray(ignore_positions, np.float64).reshape(-1, 3)
    D = pairwise_distances(pred, gt)
    pairs = _hungarian(D, match_radius_m)
    pred_of_gt = {g: p for p, g in pairs}
    left = sorted(set(range(len(pred))) - {p for p, _ in pairs})
    gone: set[int] = set()
    if left and len(ign):
        sub = _hungarian(pairwise_distances(pred[left], ign), match_radius_m)
        gone = {left[p] for p, _ in sub}
        left = [p for p in left if p not in gone]
    ignored = len(gone)
    dup_in = dup_out = fp = 0
    for p in left:
        near = np.flatnonzero(D[p] <= match_radius_m) if len(gt) else np.zeros(0, np.int64)
        near = [g for g in near.tolist() if g in pred_of_gt]
        if not near:
            fp += 1
            continue
        g = min(near, key=lambda g: D[p, g])
        if np.linalg.norm(pred[p] - pred[pred_of_gt[g]]) <= gate_m:
            dup_in += 1
        else:
            dup_out += 1
    # Density: both grids on the cells covering either set (anchored at the world origin).
    scored = pred[sorted(set(range(len(pred))) - gone)].reshape(-1, 3)
    both = np.concatenate([gt, scored])
    g_grid = density_grid(gt, cell_size_m, up_axis, both)
    p_grid = density_grid(scored, cell_size_m, up_axis, both)
    cells = []
    if g_grid.counts.size:
        for (i, j, *_, ng), (*_, npred) in zip(g_grid.cells(), p_grid.cells()):
            if ng or npred:
                cells.append((i, j, ng, npred))
    area = cell_size_m ** 2
    with_gt = [abs(ng - npred) / area for _, _, ng, npred in cells if ng]
    allc = [abs(ng - npred) / area for _, _, ng, npred in cells]
    err = [float(D[p, g]) for p, g in pairs]
    return FieldCountResult(len(gt), len(pred), len(pairs), len(gt) - len(pairs), fp, dup_in + dup_out, dup_in,
                            dup_out, ignored, float(gate_m), float(match_radius_m), float(cell_size_m),
                            float(np.mean(with_gt)) if with_gt else None, float(np.mean(allc)) if allc else None,
                            tuple(cells), float(np.mean(err)) if err else None)


def read_gt_counting(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(ids, positions (G,3), countable (G,) bool) of ``gt_counting.csv``."""
    header = "id,x,y,z,diameter_m,row,frames_countable,countable"
    rows = read_csv_rows(path, f"gt_counting.csv ({header})")
    try:
        ids = np.array([int(r["id"]) for r in rows], np.int64)
        pos = np.array([[float(r["x"]), float(r["y"]), float(r["z"])] for r in rows]).reshape(-1, 3)
        ok = np.array([int(r["countable"]) == 1 for r in rows], bool)
    except (KeyError, ValueError, TypeError):
        raise InputError(path, f"expected a CSV with header {header}") from None
    return ids, pos, ok


def run_eval_count(gt_dir: Path, pred_dir: Path, cfg, out: Optional[Path] = None,
                   overwrite: bool = False) -> FieldCountResult:
    """``fruittrack eval-count``: read ``GT/gt_counting.csv`` (+ ``gt_count.json``) and ``PRED/fruits.csv``,
    evaluate, write ``metrics.json``, ``metrics.md`` and ``cells.csv`` to ``out`` (default ``PRED/eval_count``)."""
    import json

    from ..io import atomic_output_dir
    from ..outputs import read_fruits_csv

    gt_dir, pred_dir = Path(gt_dir), Path(pred_dir)
    _, gpos, countable = read_gt_counting(gt_dir / "gt_counting.csv")
    info = {}
    if (gt_dir / "gt_count.json").is_file():
        try:
            info = json.loads((gt_dir / "gt_count.json").read_text())
        except ValueError:
            raise InputError(gt_dir / "gt_count.json", "expected JSON (written by fruittrack simulate-field)") from None
    fruits = read_fruits_csv(pred_dir / "fruits.csv")
    c = cfg.counting
    keep = fruits.n_observations >= c.min_observations
    gate = c.resolved_gate_m()
    if c.eval_match_radius_m is not None:
        radius = float(c.eval_match_radius_m)
    else:
        radius = gate + float(info.get("max_drift_offset_m", c.max_drift_m))
    res = evaluate_field_count(gpos[countable], fruits.centroids[keep], gate, radius, c.cell_size_m, c.up_axis,
                               gpos[~countable])
    out = Path(out) if out is not None else pred_dir / "eval_count"
    with atomic_output_dir(out, overwrite or out == pred_dir / "eval_count") as stage:
        (stage / "metrics.json").write_text(json.dumps({"counting": res.to_dict(), "gt": str(gt_dir),
                                                        "pred": str(pred_dir), "drive": info.get("drive")},
                                                       indent=2) + "\n")
        (stage / "metrics.md").write_text(res.to_markdown())
        lines = ["cell_i,cell_j,gt_count,pred_count,gt_density_per_m2,pred_density_per_m2"]
        a = c.cell_size_m ** 2
        lines += [f"{i},{j},{g},{p},{g / a:.6g},{p / a:.6g}" for i, j, g, p in res.cells]
        (stage / "cells.csv").write_text("\n".join(lines) + "\n")
    return res
