"""Boxes to fruit landmarks, frame by frame: step 3 of the windowed loop (loop.py; the CoTracker fruit-tracking
paper, Sec. 2.5-2.6 and Fig. 1).

In each window frame a box is *covered* when the tracked point of a fruit landmark lies inside it and continues that
fruit's previous box (:meth:`BoxAssociation._cover`); an uncovered box then continues a fruit whose point the
tracker lost (:meth:`~BoxAssociation._continue_lost`), or goes to a triangulated fruit whose projection falls
inside it (:meth:`~BoxAssociation._reidentify`); the centroids of the boxes still uncovered become new point
queries (:meth:`~BoxAssociation._query`).
"""

from __future__ import annotations

import numpy as np

from . import sfm


def box_centers(boxes: np.ndarray) -> np.ndarray:
    return np.stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2], axis=1)


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> list[tuple[int, int]]:
    """One-to-one pairs (point, box) with the point inside the box, nearest to the box centre (relative to the
    box size) first. Deterministic."""
    if len(points) == 0 or len(boxes) == 0:
        return []
    p = points[:, None, :]
    inside = ((p[..., 0] >= boxes[None, :, 0]) & (p[..., 0] <= boxes[None, :, 2])
              & (p[..., 1] >= boxes[None, :, 1]) & (p[..., 1] <= boxes[None, :, 3]))
    c = box_centers(boxes)
    size = np.maximum(np.hypot(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]), 1e-6)
    cost = np.linalg.norm(p - c[None], axis=2) / size[None]
    cost[~inside] = np.inf
    pairs, used_p, used_b = [], set(), set()
    order = np.lexsort((np.arange(cost.size), cost.ravel()))
    for k in order:
        v = cost.flat[k]
        if not np.isfinite(v):
            break
        i, j = divmod(int(k), cost.shape[1])
        if i in used_p or j in used_b:
            continue
        pairs.append((i, j))
        used_p.add(i)
        used_b.add(j)
    return pairs


def iou_pairs(iou: np.ndarray, min_iou: float) -> list[tuple[int, int]]:
    """One-to-one pairs (row, col) of an IoU matrix with IoU >= ``min_iou``, largest first (ties by row, then
    column)."""
    from ..tracking import greedy_one_to_one

    return greedy_one_to_one(-iou, -min_iou)


class BoxAssociation:
    """The association steps of :class:`~fruittrack.monocular.loop.WindowedSfM` (a mixin: the state is the
    loop's)."""

    def _associate(self, frames: list[int], tracks: dict) -> None:
        """Step 3 of the loop, frame by frame: covered boxes, then the previous frame's boxes continued, then
        re-identification by projection, then new point queries at the centroids of the boxes still uncovered."""
        for t, f in enumerate(frames):
            if f not in self.assign:
                self.assign[f] = {}
                self._cover(frames, t, tracks)
            taken = self.assign[f]
            uncovered = [b for b in range(len(self.frame_boxes[f][0])) if b not in taken]
            if not uncovered:
                continue
            requery = self._continue_lost(f, uncovered, taken)
            uncovered = [b for b in uncovered if b not in taken]
            if self.p.reidentify and f in self.poses and uncovered:
                requery += self._reidentify(f, uncovered, taken, tracks)
                uncovered = [b for b in uncovered if b not in taken]
            self._query(frames, t, tracks, requery, uncovered)

    def _continue_lost(self, f: int, uncovered: list[int], taken: dict[int, int]) -> list[int]:
        """The point tracker lost a fruit that was in a box in the previous frame (a fruit at the image border, a
        blurred or changed patch): the uncovered box overlapping its previous box most (IoU >=
        ``box_continuity_min_iou``) continues it.
        Fills ``taken``; returns the ids whose point is to be queried again."""
        from ..geometry import box_iou

        prev_a, prev_b = self.assign.get(f - 1, {}), self.frame_boxes.get(f - 1, (np.zeros((0, 4)), None))[0]
        in_frame = set(taken.values())
        lost = [(b0, lid) for b0, lid in prev_a.items() if lid not in in_frame]
        if not lost:
            return []
        B = self.frame_boxes[f][0]
        requery = []
        iou = box_iou(prev_b[[b0 for b0, _ in lost]], B[uncovered])
        for i, j in iou_pairs(iou, self.p.box_continuity_min_iou):
            taken[uncovered[j]] = lost[i][1]
            requery.append(lost[i][1])
        return requery

    def _reidentify(self, f: int, uncovered: list[int], taken: dict[int, int], tracks: dict) -> list[int]:
        """A triangulated fruit not in a box in frame ``f`` whose projection falls inside an uncovered box takes it
        (Sec. 2.6: the landmark projections keep an id through an occlusion). Fills ``taken``; returns the ids."""
        in_frame = set(taken.values())
        cand = [lm for lm in self.landmarks.values() if lm.fruit and lm.X is not None and lm.id not in in_frame]
        if not cand:
            return []
        B = self.frame_boxes[f][0]
        uv, z = sfm.project_points(self.K, self.poses[f], np.array([lm.X for lm in cand]))
        cidx = np.flatnonzero(z > 0)
        requery = []
        for i, j in points_in_boxes(uv[cidx], B[uncovered]):
            lm = cand[cidx[i]]
            taken[uncovered[j]] = lm.id
            requery.append(lm.id)
            if lm.id not in self.cont and lm.id not in tracks:
                self.stats["reidentified"] += 1
        return requery

    def _query(self, frames: list[int], t: int, tracks: dict, requery: list[int], uncovered: list[int]) -> None:
        """Point queries at window frame ``t`` (Fig. 1): at the box centres of the ``requery`` fruits (their track
        from t on replaces the old one) and of the ``uncovered`` boxes; a new track seen in at least
        ``min_visible_in_window`` frames becomes a fruit landmark and takes the uncovered boxes of earlier window
        frames that contain its point (tracked backward)."""
        T = len(frames)
        f = frames[t]
        taken = self.assign[f]
        C = box_centers(self.frame_boxes[f][0])
        rq_boxes = [b for b, lid in taken.items() if lid in requery]
        q = [(t, *C[b]) for b in rq_boxes] + [(t, *C[b]) for b in uncovered]
        if not q:
            return
        P, V = self.tracker.track(np.array(q, np.float64))
        for k, b in enumerate(rq_boxes):
            lid = taken[b]
            new_p, new_v = P[:, k].astype(np.float64), V[:, k]
            if lid in tracks:
                old_p, old_v = tracks[lid]
                keep_old = (np.arange(T) < t) & old_v
                new_p = np.where(keep_old[:, None], old_p, new_p)
                new_v = np.where(np.arange(T) < t, old_v | new_v, new_v)
            tracks[lid] = (new_p, new_v)
        for k, b in enumerate(uncovered, start=len(rq_boxes)):
            vis = V[:, k]
            if vis.sum() < self.p.min_visible_in_window:
                continue
            lm = self._new_landmark(True)
            tracks[lm.id] = (P[:, k].astype(np.float64), vis.copy())
            taken[b] = lm.id
            for t2 in range(t):
                if not vis[t2]:
                    continue
                f2 = frames[t2]
                B2, _ = self.frame_boxes[f2]
                a2 = self.assign.setdefault(f2, {})
                free = [bb for bb in range(len(B2)) if bb not in a2]
                if not free:
                    continue
                pairs = points_in_boxes(P[t2, k][None].astype(np.float64), B2[free])
                if pairs:
                    a2[free[pairs[0][1]]] = lm.id

    def _cover(self, frames: list[int], t: int, tracks: dict) -> None:
        """Boxes of window frame ``t`` covered by the tracked point of a fruit landmark (one-to-one, Sec. 2.5).

        A box continues the previous frame's box of a fruit when they overlap (IoU >= ``box_continuity_min_iou``
        after moving the old box with the fruit's point). A point in a box that does not continue its own fruit's
        box, or, for a fruit that had no box in the previous frame, in a box that continues another fruit's, has
        left its fruit: the fruit
        went behind an occluder (a fruit in front, a leaf) and Lucas-Kanade, which has no visibility flag (unlike
        the seed's CoTracker), followed the occluder. Its track ends there; the fruit comes back by its box (the
        previous-frame rule of :meth:`_associate`) or by its projection (re-identification)."""
        f = frames[t]
        B, _ = self.frame_boxes[f]
        continued = self._continued_boxes(frames, t, tracks) if t > 0 else {}
        owner = {b: lid for lid, b in continued.items()}
        prev = {lid for lid in self.assign.get(f - 1, {}).values()} if t > 0 else set()
        while True:
            fruit_ids = [lid for lid in tracks if lid > 0 and tracks[lid][1][t]]
            pts = np.array([tracks[lid][0][t] for lid in fruit_ids]).reshape(-1, 2)
            pairs = points_in_boxes(pts, B)
            left = [fruit_ids[i] for i, b in pairs
                    if (fruit_ids[i] in prev and continued.get(fruit_ids[i]) != b)
                    or (fruit_ids[i] not in prev and owner.get(b, fruit_ids[i]) != fruit_ids[i])]
            if not left:
                break
            for lid in left:
                V = tracks[lid][1].copy()
                V[t:] = False
                tracks[lid] = (tracks[lid][0], V)
            self.stats["points_left_fruit"] = self.stats.get("points_left_fruit", 0) + len(left)
        self.assign[f] = {b: fruit_ids[i] for i, b in pairs}

    def _continued_boxes(self, frames: list[int], t: int, tracks: dict) -> dict[int, int]:
        """{fruit landmark id: index of the box of window frame ``t`` that continues its box of frame t-1} (IoU >=
        ``box_continuity_min_iou`` after moving the old box by the landmark's point motion, or not at all when the
        point is not seen in both frames); one-to-one, best overlap first."""
        from ..geometry import box_iou

        f = frames[t]
        B = self.frame_boxes[f][0]
        B_prev = self.frame_boxes[frames[t - 1]][0]
        prev = sorted(self.assign.get(frames[t - 1], {}).items())
        if not prev or not len(B):
            return {}
        moved = []
        for b0, lid in prev:
            P, V = tracks.get(lid, (None, np.zeros(t + 1, bool)))
            shift = P[t] - P[t - 1] if V[t] and V[t - 1] else np.zeros(2)
            moved.append(B_prev[b0] + np.r_[shift, shift])
        out = {}
        for i, j in iou_pairs(box_iou(np.array(moved), B), self.p.box_continuity_min_iou):
            out[prev[i][1]] = j
        return out
