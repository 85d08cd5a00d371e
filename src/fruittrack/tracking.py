"""Intra-session fruit tracking (Lobefaro et al. 2025, Sec. III-B) and the paper's 2D baselines (Table III).

Every tracker (:class:`Tracker`) takes the detections of one frame (:class:`~fruittrack.instances.FrameObservations`:
3D centroids in the world frame, boxes, masks) and returns one id per detection; at the end of the session
``finish`` gives the final ids (:class:`SessionResult`). Ids are positive integers, unique over the session. No two
detections of one frame ever take the same id: candidate pairs are resolved one-to-one, nearest first. The
inter-session associators of :mod:`fruittrack.association` follow the same interface.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

from .fruit_size import hue_deg_of_rgb
from .geometry import box_iou

if TYPE_CHECKING:
    from .instances import FrameObservations

log = logging.getLogger(__name__)


def ripeness_hue_deg(rgb: np.ndarray) -> float:
    """Hue in degrees of one colour on the ripening scale (:func:`fruittrack.fruit_size.hue_deg_of_rgb`: green 120,
    yellow 60, orange 30, red 0, purplish reds below 0; NaN for a grey). Ripening only ever lowers it."""
    return float(hue_deg_of_rgb(np.asarray(rgb, dtype=np.float64).reshape(1, 3))[0])


def median_hue_deg(colors: list) -> float:
    """:func:`ripeness_hue_deg` of the per-channel median of observed mask colours (NaN when there are none)."""
    return ripeness_hue_deg(np.median(np.asarray(colors), axis=0)) if len(colors) else float("nan")


def greedy_one_to_one(cost: np.ndarray, gate: float) -> list[tuple[int, int]]:
    """Pairs (row, col) with cost <= gate, taken in increasing cost, each row and column at most once.

    Ties are broken by (row, col) so the result is deterministic.
    """
    if cost.size == 0:
        return []
    rows, cols = np.nonzero(cost <= gate)
    order = np.lexsort((cols, rows, cost[rows, cols]))
    used_r, used_c, pairs = set(), set(), []
    for k in order:
        r, c = int(rows[k]), int(cols[k])
        if r not in used_r and c not in used_c:
            used_r.add(r)
            used_c.add(c)
            pairs.append((r, c))
    return pairs


def pairwise_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    return np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))


@dataclass
class Track:
    """Everything known about one fruit of the session."""

    id: int
    centroid: np.ndarray  # the database entry used for matching (Sec. III-B)
    observations: list = field(default_factory=list)  # centroids_world of each observation
    diameters: list = field(default_factory=list)
    complete_view: list = field(default_factory=list)
    frames: list = field(default_factory=list)
    colors: list = field(default_factory=list)
    first_frame: int = -1
    last_frame: int = -1

    @property
    def n_observations(self) -> int:
        return len(self.observations)

    def robust_centroid(self) -> np.ndarray:
        """Median of the observed centroids: the entry point for anything judged after the session."""
        return np.median(np.asarray(self.observations), axis=0)

    def hue_deg(self) -> float:
        """Ripeness hue of the fruit, from the median of its observed colours (:func:`median_hue_deg`)."""
        return median_hue_deg(self.colors)

    def diameter(self) -> float:
        """Median size estimate over the observations, from complete views (box off the image border) where any
        has a size (Sec. III-B, :mod:`fruittrack.instances` rule 4)."""
        d = np.asarray(self.diameters, dtype=np.float64)
        full = np.asarray(self.complete_view, dtype=bool)
        ok = np.isfinite(d)
        if (ok & full).any():
            ok &= full
        return float(np.median(d[ok])) if ok.any() else float("nan")

    @staticmethod
    def joined(fid: int, tracks: list["Track"]) -> "Track":
        """The tracks that carry one final id (fragments joined at the end of a session) as one track: their
        observations in track order, seen from the first track's first frame to the last one's last."""
        t = Track(fid, tracks[0].centroid, first_frame=min(s.first_frame for s in tracks),
                  last_frame=max(s.last_frame for s in tracks))
        for s in tracks:
            t.observations += s.observations
            t.diameters += s.diameters
            t.complete_view += s.complete_view
            t.frames += s.frames
            t.colors += s.colors
        return t


@dataclass
class SessionResult:
    """The final ids of a session, from :meth:`Tracker.finish`."""

    lut: dict  # provisional id -> final id (ids that keep theirs may be left out)
    fruit_tracks: dict  # final id -> the tracks that carry it
    status: dict = field(default_factory=dict)  # across sessions: final id -> "matched" | "new"
    missing_ref_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # reference ids not seen
    gate_used_m: float | None = None  # the inter-session gate after adaptation (3D association)
    n_ambiguous: int = 0  # pairs left unmatched by the distance-ratio test (Hungarian association)
    n_shrunk: int = 0  # pairs refused because the later fruit measures much smaller (association.min_size_ratio)

    @property
    def final_ids(self) -> np.ndarray:
        """(M,) the session's fruit ids, sorted."""
        return np.array(sorted(self.fruit_tracks), dtype=np.int64)

    @property
    def n_matched(self) -> int:
        return sum(1 for s in self.status.values() if s == "matched")

    def fruits(self) -> list[Track]:
        """One :meth:`Track.joined` per final id, in id order."""
        return [Track.joined(fid, self.fruit_tracks[fid]) for fid in sorted(self.fruit_tracks)]


class Tracker(Protocol):
    """What the session loop (:func:`fruittrack.session.run_session`) asks of a tracker: one id per observation
    of every frame, then the final ids."""

    def step(self, obs: FrameObservations) -> np.ndarray: ...

    def finish(self) -> SessionResult: ...


class TrackBook:
    """The centroid database C_db of Sec. III-B with the per-fruit statistics of the outputs."""

    def __init__(self, update: str, first_id: int = 1):
        if update not in ("overwrite", "cma"):
            raise ValueError(f"unknown centroid update rule {update!r}")
        self.update = update
        self.tracks: dict[int, Track] = {}
        self.next_id = first_id

    def new(self, frame: int, centroid: np.ndarray, diameter: float, complete: bool, color=None) -> int:
        tid = self.next_id
        self.next_id += 1
        self.tracks[tid] = Track(tid, np.array(centroid, dtype=np.float64), first_frame=frame)
        self.observe(tid, frame, centroid, diameter, complete, color)
        return tid

    def observe(self, tid: int, frame: int, centroid: np.ndarray, diameter: float, complete: bool,
                color=None) -> None:
        """Add an observation to fruit ``tid`` (created if it is not in the book yet)."""
        if tid not in self.tracks:
            self.tracks[tid] = Track(tid, np.array(centroid, dtype=np.float64), first_frame=frame)
            self.next_id = max(self.next_id, tid + 1)
        t = self.tracks[tid]
        n = len(t.observations)
        if n and self.update == "cma":
            t.centroid = (t.centroid * n + centroid) / (n + 1)  # cumulative moving average (Lee et al., Eq. 7)
        else:
            t.centroid = np.array(centroid, dtype=np.float64)  # overwrite with the newest (Lobefaro et al. 2025 Fig. 3)
        t.observations.append(np.array(centroid, dtype=np.float64))
        t.diameters.append(float(diameter))
        t.complete_view.append(bool(complete))
        t.frames.append(int(frame))
        if color is not None:
            t.colors.append(np.asarray(color, dtype=np.float64))
        t.last_frame = frame

    def record(self, obs: FrameObservations, matched: dict[int, int], only: list | None = None) -> np.ndarray:
        """Give detection k the id ``matched[k]`` (observed) or a new id, for every k (or those in ``only``).

        Returns the ids (len(obs),), 0 where a detection was not in ``only``.
        """
        ids = np.zeros(len(obs), np.int64)
        for k in range(len(obs)) if only is None else only:
            args = (obs.frame_index, obs.centroids_world[k], obs.diameters_m[k], not obs.touches_border[k],
                    None if obs.colors_rgb is None else obs.colors_rgb[k])
            if k in matched:
                ids[k] = matched[k]
                self.observe(matched[k], *args)
            else:
                ids[k] = self.new(*args)
        return ids

    def ids(self) -> np.ndarray:
        return np.fromiter(self.tracks.keys(), dtype=np.int64, count=len(self.tracks))

    def centroids(self, ids: np.ndarray | None = None) -> np.ndarray:
        ids = self.ids() if ids is None else ids
        return np.array([self.tracks[int(i)].centroid for i in ids]).reshape(-1, 3)

    def result(self, merge_gate_m: float | None) -> SessionResult:
        """Every track its own fruit, or with ``merge_gate_m`` fragments of one fruit joined
        (:func:`merge_fragments`)."""
        tracks = list(self.tracks.values())
        lut = merge_fragments(tracks, merge_gate_m) if merge_gate_m is not None else {}
        groups: dict[int, list[Track]] = {}
        for t in tracks:
            groups.setdefault(lut.get(t.id, t.id), []).append(t)
        return SessionResult(lut, groups)


class Centers3DTracker:
    """Nearest neighbour of 3D centroids within a gate (Lobefaro et al. 2025 Sec. III-B, ``centers3d``).
    ``merge_gate_m``: join fragments of one fruit at the end of the session (None: keep every track)."""

    def __init__(self, gate_m: float, update: str, merge_gate_m: float | None = None):
        self.gate_m, self.merge_gate_m = gate_m, merge_gate_m
        self.book = TrackBook(update)

    def step(self, obs: FrameObservations) -> np.ndarray:
        db_ids = self.book.ids()
        pairs = greedy_one_to_one(pairwise_distances(obs.centroids_world, self.book.centroids(db_ids)), self.gate_m)
        return self.book.record(obs, {r: int(db_ids[c]) for r, c in pairs})

    def finish(self) -> SessionResult:
        return self.book.result(self.merge_gate_m)


def box_centers(boxes: np.ndarray) -> np.ndarray:
    return np.stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2], axis=1)


class BoxRule:
    """The paper's 2D matching rules (Table III): ``centers2d``, nearest box centre within ``gate_px``; ``iou``,
    best box IoU >= ``min_iou`` (the authors' code)."""

    def __init__(self, method: str, gate_px: float, min_iou: float):
        if method not in ("centers2d", "iou"):
            raise ValueError(f"unknown 2D tracking method {method!r}")
        self.method, self.gate_px, self.min_iou = method, gate_px, min_iou

    def pairs(self, boxes_a: np.ndarray, boxes_b: np.ndarray) -> list[tuple[int, int]]:
        """One-to-one pairs (index in a, index in b) of boxes xyxy, best first."""
        if self.method == "centers2d":
            return greedy_one_to_one(pairwise_distances(box_centers(boxes_a), box_centers(boxes_b)), self.gate_px)
        return greedy_one_to_one(1.0 - box_iou(boxes_a, boxes_b), 1.0 - self.min_iou)


class PreviousFrameTracker:
    """The paper's 2D baselines: match against the detections of the previous frame only (Table III), by
    :class:`BoxRule`. ``merge_gate_m`` as :class:`Centers3DTracker`."""

    def __init__(self, method: str, gate_px: float, min_iou: float, update: str, merge_gate_m: float | None = None):
        self.rule = BoxRule(method, gate_px, min_iou)
        self.merge_gate_m = merge_gate_m
        self.book = TrackBook(update)
        self._prev_boxes = np.zeros((0, 4))
        self._prev_ids = np.zeros(0, np.int64)

    def step(self, obs: FrameObservations) -> np.ndarray:
        pairs = self.rule.pairs(obs.boxes_xyxy, self._prev_boxes)
        ids = self.book.record(obs, {r: int(self._prev_ids[c]) for r, c in pairs})
        self._prev_boxes, self._prev_ids = obs.boxes_xyxy.copy(), ids.copy()
        return ids

    def finish(self) -> SessionResult:
        return self.book.result(self.merge_gate_m)


def make_tracker(cfg) -> Centers3DTracker | PreviousFrameTracker:
    """Factory from ``TrackingConfig``; fragments are joined with the 3D gate (``merge_fragments``)."""
    merge_gate_m = cfg.gate_m if cfg.merge_fragments else None
    if cfg.method == "centers3d":
        return Centers3DTracker(cfg.gate_m, cfg.update, merge_gate_m)
    return PreviousFrameTracker(cfg.method, cfg.gate_px, cfg.min_iou, cfg.update, merge_gate_m)


def merge_fragments(tracks: list[Track], gate_m: float, anchors: dict[int, int] | None = None) -> dict[int, int]:
    """Join tracks that are one fruit seen in two separate stretches: robust centroids within ``gate_m`` and never
    observed in the same frame. Returns {track id: id of the track it joins} (the oldest track keeps its id).

    ``anchors`` optionally fixes the final id of some tracks (e.g. matched to a reference fruit); a fragment may
    join an anchored track, but two differently anchored tracks are never joined.
    """
    anchors = anchors or {}
    order = sorted(tracks, key=lambda t: (t.first_frame, t.id))
    if len(order) < 2:
        return {}
    cents = np.array([t.robust_centroid() for t in order])
    parent = list(range(len(order)))
    frames = [set(t.frames) for t in order]
    anchor = [anchors.get(t.id) for t in order]

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    d = pairwise_distances(cents, cents)
    iu, ju = np.nonzero(np.triu(d <= gate_m, 1))
    for k in np.lexsort((ju, iu, d[iu, ju])):
        a, b = find(int(iu[k])), find(int(ju[k]))
        if a == b or frames[a] & frames[b]:
            continue
        if anchor[a] is not None and anchor[b] is not None and anchor[a] != anchor[b]:
            continue
        keep, drop = (a, b) if a < b else (b, a)
        parent[drop] = keep
        frames[keep] |= frames[drop]
        anchor[keep] = anchor[keep] if anchor[keep] is not None else anchor[drop]
    return {order[i].id: order[find(i)].id for i in range(len(order)) if find(i) != i}
