"""Inter-session association (Lobefaro et al. 2025, Sec. III-E): give the fruits of a later session their reference
ids. Each associator is a :class:`~fruittrack.tracking.Tracker`: ``step`` per frame, ``finish`` for the final ids.

Two 3D rules, selected by ``association.final_assignment``:

- :class:`GreedyAssociator` (``greedy``), the paper's rule per frame: a detection's centroid first searches the
  reference fruits within the wide gate (one detection per reference fruit per frame), else the fruits new in this
  session within the intra-session gate, else it founds a new fruit with an id above every reference id. Matched
  centroids are overwritten. (The authors' code's index bug, which hands new fruits reference ids, is not
  reproduced.)
- :class:`HungarianAssociator` (``hungarian``, default): the current session is tracked on its own (Sec. III-B),
  and at the end of the session whole tracks are assigned one-to-one to reference fruits by minimum total centroid
  distance within the wide gate (Kuhn's Hungarian method), so no reference id can end up on two fruits; fragments
  of one fruit (never seen in the same frame, centroids within the intra-session gate) share an id. With
  ``adaptive_gate`` the wide gate is then narrowed to the displacements this pair of sessions actually shows (see
  :func:`adaptive_gate`), pairs whose colour went back from ripe towards green are refused (fruits ripen one way)
  and, with ``max_distance_ratio`` below 1, pairs with a rival about as close are left unmatched
  (:func:`distinct_pairs`).

And the paper's 2D baselines across sessions (Table IV): :class:`Inter2DAssociator`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .instances import FrameObservations
from .tracking import (BoxRule, Centers3DTracker, SessionResult, Track, TrackBook, greedy_one_to_one, merge_fragments,
                       pairwise_distances)

if TYPE_CHECKING:
    from .config import AssociationConfig, TrackingConfig

log = logging.getLogger(__name__)


def hungarian_gated(cost: np.ndarray, gate: float) -> list[tuple[int, int]]:
    """Minimum-cost one-to-one pairs where leaving a row or a column unpaired costs ``gate / 2``.

    A pair is therefore kept only when it is cheaper than leaving both of its members alone (cost < gate), and a
    far pair is never forced just to pair more: a harvested fruit's id is not handed to a new fruit nearby when that
    would push the true owner of another id away.
    """
    from scipy.optimize import linear_sum_assignment

    n, m = cost.shape
    if n == 0 or m == 0:
        return []
    big = 1e6 * (1.0 + gate)
    half = gate / 2.0
    full = np.full((n + m, m + n), big)
    full[:n, :m] = np.where(cost < gate, cost, big)
    full[:n, m:][np.diag_indices(n)] = half  # row i unpaired
    full[n:, :m][np.diag_indices(m)] = half  # column j unpaired
    full[n:, m:] = 0.0
    r, c = linear_sum_assignment(full)
    return [(int(i), int(j)) for i, j in zip(r, c) if i < n and j < m and cost[i, j] < gate]


def adaptive_gate(distances: np.ndarray, gate: float, min_pairs: int, floor: float = 0.0) -> float:
    """Tukey's far-out fence on the displacements of a first assignment: Q3 + 3 IQR, never above ``gate``.

    Fruits of one row move by similar amounts between two sessions (Lobefaro et al. 2025, Table V: 3-5 cm after
    days, ~17 cm on a row that was worked on); a pair far outside that spread is more likely a new fruit beside a
    harvested one.
    The fence suits the skewed distribution of displacement lengths better than a symmetric rule. It never drops
    below ``floor`` (the intra-session gate): two sessions are not asked to agree better than two frames of one.
    """
    if len(distances) < min_pairs:
        return gate
    q1, q3 = np.percentile(distances, [25, 75])
    return float(min(gate, max(floor, q3 + 3.0 * (q3 - q1))))


def distinct_pairs(cost: np.ndarray, pairs: list[tuple[int, int]], ratio: float) -> list[tuple[int, int]]:
    """Lowe's ratio test on assigned pairs: ``(i, j)`` is kept only when ``cost[i, j]`` is below ``ratio`` times the
    next-cheapest cost of row ``i`` and of column ``j``, i.e. when no other fruit lies about as close. ``ratio >= 1``
    keeps every pair."""
    if ratio >= 1.0:
        return list(pairs)
    kept = []
    for i, j in pairs:
        others = np.concatenate([np.delete(cost[i], j), np.delete(cost[:, j], i)])
        if not len(others) or cost[i, j] < ratio * others.min():
            kept.append((i, j))
    return kept


class _ReferenceIds:
    """The reference's fruit ids, and the ids above them that fruits new in this session take."""

    def __init__(self, ref_ids: np.ndarray):
        self.ref_ids = np.asarray(ref_ids, np.int64)
        self.first_new_id = int(self.ref_ids.max()) + 1 if len(self.ref_ids) else 1

    def _result(self, lut: dict, fruit_tracks: dict, **stats) -> SessionResult:
        """Status of every final id (matched: a reference id) and the reference ids not found."""
        status = {fid: ("matched" if fid < self.first_new_id else "new") for fid in fruit_tracks}
        found = {fid for fid, s in status.items() if s == "matched"}
        missing = np.array([i for i in self.ref_ids if int(i) not in found], dtype=np.int64)
        return SessionResult(lut, fruit_tracks, status, missing, **stats)


class GreedyAssociator(_ReferenceIds):
    """The paper's per-frame rule (``final_assignment: greedy``; see the module docstring)."""

    def __init__(self, ref_ids: np.ndarray, ref_centroids: np.ndarray, a: "AssociationConfig", t: "TrackingConfig"):
        super().__init__(ref_ids)
        self.ref_gate_m, self.gate_m = a.ref_gate_m, t.gate_m
        self._ref_db = np.asarray(ref_centroids, np.float64).reshape(-1, 3).copy()
        self._ref_book = TrackBook(t.update)  # observations of reference fruits, keyed by reference id
        self._new = TrackBook(t.update, first_id=self.first_new_id)

    def step(self, obs: FrameObservations) -> np.ndarray:
        pairs = greedy_one_to_one(pairwise_distances(obs.centroids_world, self._ref_db), self.ref_gate_m)
        for r, c in pairs:
            self._ref_db[c] = obs.centroids_world[r]  # the matched centre is overwritten (the authors' rule)
        ids = self._ref_book.record(obs, {r: int(self.ref_ids[c]) for r, c in pairs}, only=[r for r, _ in pairs])
        rest = np.array(sorted(set(range(len(obs))) - {r for r, _ in pairs}), dtype=np.int64)
        new_ids = self._new.ids()
        pairs2 = greedy_one_to_one(pairwise_distances(obs.centroids_world[rest], self._new.centroids(new_ids)),
                                   self.gate_m)
        matched = {int(rest[r]): int(new_ids[c]) for r, c in pairs2}
        return ids + self._new.record(obs, matched, only=[int(k) for k in rest])

    def finish(self) -> SessionResult:
        tracks = {**self._ref_book.tracks, **self._new.tracks}
        return self._result({}, {tid: [t] for tid, t in tracks.items()}, gate_used_m=self.ref_gate_m)


class HungarianAssociator(_ReferenceIds):
    """Whole tracks of the session assigned to reference fruits at its end (``final_assignment: hungarian``; see
    the module docstring), with the settings of ``cfg.association`` (``a``) and ``cfg.tracking`` (``t``):
    ``merge_fragments``: fragments of one fruit share an id; ``adaptive_gate``: the Tukey-fence gate
    (:func:`adaptive_gate`); ``ripening_order`` with ``ref_hue_deg``: refuse pairs that went back towards green by
    more than ``max_hue_regress_deg``; ``max_distance_ratio`` below 1: the ratio test (:func:`distinct_pairs`);
    ``min_size_ratio`` with ``ref_diameter_m``: the size rule (:attr:`wants_sizes`)."""

    def __init__(self, ref_ids: np.ndarray, ref_centroids: np.ndarray, a: "AssociationConfig", t: "TrackingConfig",
                 ref_hue_deg: np.ndarray | None = None, ref_diameter_m: np.ndarray | None = None,
                 ref_fitted: np.ndarray | None = None):
        super().__init__(ref_ids)
        self.ref_centroids = np.asarray(ref_centroids, np.float64).reshape(-1, 3)
        self.ref_gate_m, self.gate_m = a.ref_gate_m, t.gate_m
        self.merge = t.merge_fragments
        self.adaptive, self.adaptive_min_pairs = a.adaptive_gate, a.adaptive_min_pairs
        self.gate_used_m = a.ref_gate_m
        self.ref_hue_deg = None if ref_hue_deg is None or not a.ripening_order else np.asarray(ref_hue_deg,
                                                                                               np.float64)
        self.max_hue_regress_deg = a.max_hue_regress_deg
        self.max_distance_ratio = a.max_distance_ratio
        self.ref_diameter_m = None if ref_diameter_m is None else np.asarray(ref_diameter_m, np.float64)
        self.min_size_ratio, self.min_size_ratio_fitted = a.min_size_ratio, a.min_size_ratio_fitted
        self.ref_fitted = None if ref_fitted is None else np.asarray(ref_fitted, bool)
        self.n_ambiguous = 0  # pairs left unmatched by the ratio test
        self.n_shrunk = 0  # pairs of the plain assignment refused because the later fruit is much smaller
        self.session = Centers3DTracker(t.gate_m, t.update)

    def step(self, obs: FrameObservations) -> np.ndarray:
        return self.session.step(obs)

    @property
    def wants_sizes(self) -> bool:
        """Whether :meth:`finish` uses the measured diameter of each track (``min_size_ratio`` above 0 and a
        reference with diameters)."""
        return self.min_size_ratio > 0 and self.ref_diameter_m is not None and len(self.ref_diameter_m) == len(
            self.ref_ids)

    def tracks(self) -> list[Track]:
        """The session's tracks before the final assignment (their ids label the map and masks until then)."""
        return list(self.session.book.tracks.values())

    def finish(self, track_diameters_m: dict[int, float] | None = None,
               track_fitted: dict[int, bool] | None = None) -> SessionResult:
        """The final ids; ``track_diameters_m`` (track id -> measured diameter) enables the size rule,
        ``track_fitted`` (track id -> the diameter is an accepted sphere fit) its tighter ratio."""
        tracks = self.tracks()
        dist = self._distances(tracks, track_diameters_m, track_fitted)
        pairs = self._pairs(dist)
        anchors = {tracks[r].id: int(self.ref_ids[c]) for r, c in pairs}
        lut, fruit_tracks = self._final_ids(tracks, anchors)
        return self._result(lut, fruit_tracks, gate_used_m=self.gate_used_m, n_ambiguous=self.n_ambiguous,
                            n_shrunk=self.n_shrunk)

    def _distances(self, tracks: list[Track], track_diameters_m: dict[int, float] | None = None,
                   track_fitted: dict[int, bool] | None = None) -> np.ndarray:
        """(tracks, reference fruits) distances of robust centroids; inf where the colour went back, and where a
        pair beyond the intra-session gate would have shrunk (:attr:`wants_sizes`)."""
        cents = np.array([t.robust_centroid() for t in tracks]).reshape(-1, 3)
        dist = pairwise_distances(cents, self.ref_centroids)
        if track_diameters_m is not None and self.wants_sizes:
            # fruits grow: a far pair whose later fruit is much smaller is another fruit (NaN sizes: no opinion);
            # two accepted sphere fits are trusted to min_size_ratio_fitted, anything else to min_size_ratio
            d_cur = np.array([track_diameters_m.get(t.id, np.nan) for t in tracks], np.float64)
            ratio = np.full(dist.shape, self.min_size_ratio)
            if track_fitted is not None and self.ref_fitted is not None and len(self.ref_fitted) == len(self.ref_ids):
                fit_cur = np.array([bool(track_fitted.get(t.id, False)) for t in tracks])
                ratio[fit_cur[:, None] & self.ref_fitted[None, :]] = self.min_size_ratio_fitted
            shrunk = d_cur[:, None] < ratio * self.ref_diameter_m[None, :]
            refused = shrunk & (dist > self.gate_m) & (dist < self.ref_gate_m)
            if refused.any():  # how many pairs of the assignment without the rule it refuses
                self.n_shrunk = sum(bool(refused[r, c]) for r, c in hungarian_gated(dist, self.ref_gate_m))
                dist = np.where(refused, np.inf, dist)
        if self.ref_hue_deg is not None and len(self.ref_hue_deg) == len(self.ref_ids):
            # ripening is one-way: refuse pairs whose colour went back towards green (NaN hue: no opinion)
            hue = np.array([t.hue_deg() for t in tracks])
            regress = hue[:, None] - self.ref_hue_deg[None, :]
            dist = np.where(regress > self.max_hue_regress_deg, np.inf, dist)
        return dist

    def _pairs(self, dist: np.ndarray) -> list[tuple[int, int]]:
        """The gated assignment, narrowed by the adaptive gate and thinned by the ratio test."""
        pairs = hungarian_gated(dist, self.ref_gate_m)
        if self.adaptive and pairs:
            self.gate_used_m = adaptive_gate(np.array([dist[r, c] for r, c in pairs]), self.ref_gate_m,
                                             self.adaptive_min_pairs, floor=self.gate_m)
            if self.gate_used_m < self.ref_gate_m:
                log.info("inter-session gate narrowed from %.3f m to %.3f m (Tukey fence on %d first matches)",
                         self.ref_gate_m, self.gate_used_m, len(pairs))
                pairs = hungarian_gated(dist, self.gate_used_m)
        kept = distinct_pairs(dist, pairs, self.max_distance_ratio)
        self.n_ambiguous = len(pairs) - len(kept)
        if self.n_ambiguous:
            log.info("%d of %d inter-session pairs left as new: another fruit lies within %.2fx their distance",
                     self.n_ambiguous, len(pairs), 1.0 / self.max_distance_ratio)
        return kept

    def _final_ids(self, tracks: list[Track], anchors: dict[int, int]) -> tuple[dict, dict]:
        """Every group of joined tracks takes its anchor's reference id, or a new id above all reference ids, in
        the order the groups were first seen. Returns (track id -> final id, final id -> tracks)."""
        joins = merge_fragments(tracks, self.gate_m, anchors) if self.merge else {}
        root = {t.id: joins.get(t.id, t.id) for t in tracks}
        group_id: dict[int, int] = {}
        for tid, rid in anchors.items():
            group_id.setdefault(root[tid], rid)
        lut, fruit_tracks = {}, {}
        next_new = self.first_new_id
        for t in sorted(tracks, key=lambda t: (t.first_frame, t.id)):
            g = root[t.id]
            if g not in group_id:
                group_id[g] = next_new
                next_new += 1
            lut[t.id] = group_id[g]
            fruit_tracks.setdefault(group_id[g], []).append(t)
        return lut, fruit_tracks


@dataclass
class ReferenceFrames:
    """Per-frame boxes and ids of the reference run, for the 2D baselines (read from REF/masks)."""

    poses: np.ndarray  # (F,4,4) world_from_base of the reference run
    boxes: list  # per frame (k,4) xyxy
    ids: list  # per frame (k,)

    def nearest(self, T_world_from_base: np.ndarray) -> int:
        """The reference frame whose pose is closest in Frobenius norm of the 4x4 difference (the authors' code)."""
        return int(np.argmin(np.linalg.norm((self.poses - T_world_from_base[None]).reshape(len(self.poses), -1),
                                            axis=1)))


def read_reference_frames(ref_root, poses: np.ndarray, stems: list) -> ReferenceFrames:
    from pathlib import Path

    from .io import read_label_png
    from .segmentation.base import detections_from_label_image

    boxes, ids = [], []
    for stem in stems:
        det, lab = detections_from_label_image(read_label_png(Path(ref_root) / "masks" / f"{stem}.png"))
        boxes.append(det.boxes_xyxy.astype(np.float64))
        ids.append(lab.astype(np.int64))
    return ReferenceFrames(np.asarray(poses), boxes, ids)


class Inter2DAssociator(_ReferenceIds):
    """The paper's 2D baselines across sessions (Table IV): boxes of the current frame are matched to the boxes
    of the nearest reference frame (by pose), by centre distance (``centers2d``) or box IoU (``iou``); the rest
    by the same rule against the previous frame, else a new id above every reference id."""

    def __init__(self, method: str, ref_frames: ReferenceFrames, ref_ids: np.ndarray, gate_px: float,
                 min_iou: float, update: str):
        super().__init__(ref_ids)
        self.rule = BoxRule(method, gate_px, min_iou)
        self.ref = ref_frames
        self.book = TrackBook(update, first_id=self.first_new_id)
        self._prev_boxes = np.zeros((0, 4))
        self._prev_ids = np.zeros(0, np.int64)

    def step(self, obs: FrameObservations) -> np.ndarray:
        j = self.ref.nearest(obs.T_world_from_base)
        matched = {r: int(self.ref.ids[j][c]) for r, c in self.rule.pairs(obs.boxes_xyxy, self.ref.boxes[j])}
        rest = [k for k in range(len(obs)) if k not in matched]
        taken = set(matched.values())
        for r, c in self.rule.pairs(obs.boxes_xyxy[rest], self._prev_boxes):
            if int(self._prev_ids[c]) not in taken:
                matched[rest[r]] = int(self._prev_ids[c])
                taken.add(int(self._prev_ids[c]))
        ids = self.book.record(obs, matched)
        self._prev_boxes, self._prev_ids = obs.boxes_xyxy.copy(), ids.copy()
        return ids

    def finish(self) -> SessionResult:
        return self._result({}, {tid: [t] for tid, t in self.book.tracks.items()})


def make_associator(cfg, ref) -> GreedyAssociator | HungarianAssociator | Inter2DAssociator:
    """Factory from the configuration and the reference (a :class:`~fruittrack.outputs.MapOutput`): the 3D rule
    of Lobefaro et al. 2025 (Sec. III-E) by ``association.final_assignment`` or, with ``tracking.method``
    centers2d / iou, the paper's 2D baselines against the nearest reference frame (Table IV)."""
    t, a = cfg.tracking, cfg.association
    if t.method != "centers3d":
        frames = read_reference_frames(ref.root, ref.poses, ref.stems)
        return Inter2DAssociator(t.method, frames, ref.fruits.ids, t.gate_px, t.min_iou, t.update)
    if a.final_assignment == "greedy":
        return GreedyAssociator(ref.fruits.ids, ref.fruits.centroids, a, t)
    if a.final_assignment != "hungarian":
        raise ValueError(f"unknown final assignment {a.final_assignment!r}")
    fitted = None if ref.fruits.quality is None else ref.fruits.quality == "ok"
    return HungarianAssociator(ref.fruits.ids, ref.fruits.centroids, a, t, ref.fruits.hue_deg, ref.fruits.diameter_m,
                               fitted)
