"""The windowed track-query loop (the CoTracker fruit-tracking paper, Sec. 2.4-2.8 and Fig. 1): fruit tracks
(multi-object tracking of the detected boxes) and structure from motion from the same point tracks.

Per window of T frames (consecutive windows share one frame, so the first frame of a window always has a pose):

1. the points of the landmarks still tracked at the window's first frame, plus generic corners (Shi and Tomasi
   1994), are tracked through the window. Generic points are the extension of Sec. 4.1 ("a grid of arbitrary
   points ... supplementary tracks"): they carry the camera poses where fruits are few, and a frame without any box
   still gets a pose;
2. each window frame without a pose gets one by resection (PnP) from the triangulated landmarks it sees;
3. frame by frame (t = 0..T-1), a box is *covered* when the tracked point of a fruit landmark lies inside it
   (one-to-one, nearest to the box centre first). An uncovered box first tries the landmarks that are not in a box
   in this frame: one that was in the previous frame's box overlapping it most (IoU >= 0.3: the point tracker lost
   the fruit, e.g. at the image border) continues, else a triangulated landmark whose projection falls inside it
   takes it (the landmark projections of Sec. 2.6 that keep an id through an occlusion); either way its point is
   re-queried at the box centre. The centroids of
   the boxes still uncovered become new queries; a new point track visible in at least T/2 window frames becomes a
   new fruit landmark (Sec. 2.5), and takes the uncovered boxes containing its point;
4. landmarks seen in two posed frames with enough parallax are triangulated; bundle adjustment runs over the last
   windows every few windows, and over everything at the end (Sec. 2.7).

The observation of a fruit landmark in a frame is its tracked point while the tracker sees it, else the centre of
its box (Sec. 2.7 uses box centres: the centre of a box cut by the image border or an occluder moves over the
fruit, a tracked point does not); generic landmarks are observed at their tracked points. Poses are resected from
observations, and within a window from the generic tracks (fruit tracks get their observations after the boxes
are assigned). After the last window (Sec. 2.8), fruit landmarks that are fragments of one
fruit (never in a box in the same frame, and one's 3D point projects into the other's boxes) are joined, and fruit
landmarks in fewer than V_min boxes are dropped. A fruit id is a landmark id.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ..errors import FruittrackError
from . import sfm
from .point_tracker import PointTracker

log = logging.getLogger(__name__)


class SfmFailure(FruittrackError):
    """The monocular reconstruction could not be initialised or lost itself."""


@dataclass
class Landmark:
    id: int
    fruit: bool
    X: Optional[np.ndarray] = None  # (3,) world, once triangulated
    obs: dict = field(default_factory=dict)  # frame -> (2,) pixel observation used by the SfM
    boxes: dict = field(default_factory=dict)  # frame -> (4,) xyxy (fruit landmarks)
    scores: dict = field(default_factory=dict)  # frame -> detection score
    # X of a fruit that only a box-sized tolerance explains (see _triangulate): used to re-identify and join
    # fruits, never to estimate poses.
    loose: bool = False
    tried: int = 0  # posed observations at the last failed loose triangulation (retried when it gains one)


@dataclass(frozen=True)
class LoopParams:
    window_frames: int
    min_visible_in_window: int
    min_frames_per_fruit: int
    generic_points: int
    corner_quality: float
    corner_min_distance_px: float
    essential_threshold_px: float
    pnp_threshold_px: float
    min_pnp_inliers: int
    init_min_points: int
    init_min_parallax_px: float
    min_triangulation_angle_deg: float
    triangulation_max_error_px: float
    ba_interval_windows: int
    ba_local_windows: int
    ba_loss: str
    ba_loss_scale_px: float
    ba_max_evaluations: int
    ba_final_max_evaluations: int
    reidentify: bool
    merge_fragments: bool
    fruit_sigma_box_fraction: float
    fruits_carry_poses: bool
    seed: int = 0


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


class WindowedSfM:
    """State of one video: landmarks, poses, box assignments. Feed windows with :meth:`process_window`, then call
    :meth:`finish`."""

    def __init__(self, K: np.ndarray, width: int, height: int, tracker: PointTracker, params: LoopParams):
        self.K = np.asarray(K, np.float64)
        self.width, self.height = int(width), int(height)
        self.tracker = tracker
        self.p = params
        self.poses: dict[int, np.ndarray] = {}  # frame -> T_cam_from_world
        self.landmarks: dict[int, Landmark] = {}
        self.frame_obs: dict[int, set] = {}  # frame -> ids of the landmarks observed in it
        self.next_fruit_id = 1
        self.next_generic_id = -1  # generic landmarks have negative ids: never a fruit id
        self.cont: dict[int, np.ndarray] = {}  # landmark id -> its tracked point at the next window's first frame
        self.assign: dict[int, dict[int, int]] = {}  # frame -> {box index: fruit landmark id}
        self.frame_boxes: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.frames_seen: list[int] = []
        self.init_ref: Optional[int] = None
        self.init_pair: Optional[tuple[int, int]] = None
        self.windows = 0
        self.pnp_failures = 0
        self.ba_runs = 0
        self.stats: dict = {"reidentified": 0, "fragments_joined": 0}
        self.timer = None

    # ------------------------------------------------------------------ helpers

    def _time(self, stage: str):
        if self.timer is None:
            import contextlib

            return contextlib.nullcontext()
        return self.timer(stage)

    @property
    def initialized(self) -> bool:
        return self.init_pair is not None

    def _add_obs(self, lm: Landmark, f: int, x: np.ndarray) -> None:
        lm.obs[f] = x
        self.frame_obs.setdefault(f, set()).add(lm.id)

    def _new_landmark(self, fruit: bool) -> Landmark:
        if fruit:
            lid = self.next_fruit_id
            self.next_fruit_id += 1
        else:
            lid = self.next_generic_id
            self.next_generic_id -= 1
        lm = Landmark(lid, fruit)
        self.landmarks[lid] = lm
        return lm

    def _corners(self, gray: np.ndarray, existing: np.ndarray) -> np.ndarray:
        import cv2

        need = self.p.generic_points - len(existing)
        if need <= max(10, self.p.generic_points // 5):
            return np.zeros((0, 2))
        mask = np.full(gray.shape[:2], 255, np.uint8)
        r = max(1, int(round(self.p.corner_min_distance_px)))
        for x, y in np.round(existing).astype(int):
            cv2.circle(mask, (int(x), int(y)), r, 0, -1)
        pts = cv2.goodFeaturesToTrack(gray, maxCorners=int(need), qualityLevel=self.p.corner_quality,
                                      minDistance=self.p.corner_min_distance_px, mask=mask)
        return np.zeros((0, 2)) if pts is None else pts.reshape(-1, 2).astype(np.float64)

    # ------------------------------------------------------------------ the window

    def process_window(self, frames: list[int], grays: list, boxes: list, scores: list) -> None:
        """``frames``: sequence indices (the first is the previous window's last, except for the first window);
        ``grays`` (H,W) uint8; ``boxes`` (N_t,4) xyxy pixels and ``scores`` (N_t,) per frame."""
        T = len(frames)
        for f, b, s in zip(frames, boxes, scores):
            self.frame_boxes[f] = (np.asarray(b, np.float64).reshape(-1, 4), np.asarray(s, np.float64).reshape(-1))
            if not self.frames_seen or f > self.frames_seen[-1]:
                self.frames_seen.append(f)
        if self.init_ref is None:
            self.init_ref = frames[0]
        with self._time("point_tracking"):
            self.tracker.set_window(grays)
            cont_ids = list(self.cont)
            cont_pts = np.array([self.cont[i] for i in cont_ids]).reshape(-1, 2)
            gen_pts = cont_pts[[i < 0 for i in cont_ids]] if cont_ids else np.zeros((0, 2))
            corners = self._corners(grays[0], gen_pts) if self.p.generic_points > 0 else np.zeros((0, 2))
            new_gen = [self._new_landmark(False).id for _ in range(len(corners))]
            ids = cont_ids + new_gen
            pts0 = np.vstack([cont_pts, corners])
            q = np.c_[np.zeros(len(pts0)), pts0]
            P, V = self.tracker.track(q)
        # Tracks of this window: landmark id -> (points (T,2), visible (T,)).
        tracks = {lid: (P[:, k].astype(np.float64), V[:, k].copy()) for k, lid in enumerate(ids)}
        fresh = set(new_gen)
        for lid in ids:
            if lid < 0:
                pts, vis = tracks[lid]
                lm = self.landmarks[lid]
                for t in np.flatnonzero(vis):
                    if t > 0 or lid in fresh:
                        self._add_obs(lm, frames[t], pts[t].copy())
        with self._time("sfm"):
            if self.initialized:
                for t in range(T):
                    if frames[t] not in self.poses:
                        self._resect(frames[t], tracks, frames, t)
        with self._time("association"):
            self._associate(frames, tracks)
        # Record the fruit observations of the window: the tracked point where the tracker still sees it (one fixed
        # point of the fruit: consistent between views, unlike the centre of a box cut by the image border or an
        # occluder), else the box centre (Sec. 2.7).
        for t, f in enumerate(frames):
            B, S = self.frame_boxes[f]
            C = box_centers(B) if len(B) else np.zeros((0, 2))
            for b, lid in self.assign.get(f, {}).items():
                lm = self.landmarks[lid]
                tr = tracks.get(lid)
                x = tr[0][t].copy() if tr is not None and tr[1][t] else C[b].copy()
                self._add_obs(lm, f, x)
                lm.boxes[f], lm.scores[f] = B[b].copy(), float(S[b])
        self.cont = {lid: pts[T - 1].copy() for lid, (pts, vis) in tracks.items() if vis[T - 1]}
        with self._time("sfm"):
            if not self.initialized:
                self._try_initialize(frames)
            if self.initialized:
                newly = [f for f in self.frames_seen if f not in self.poses and self._resect(f)]
                self._triangulate(set(frames) | set(newly))
        self.windows += 1
        if self.initialized and self.p.ba_interval_windows > 0 and self.windows % self.p.ba_interval_windows == 0:
            with self._time("bundle_adjustment"):
                self._local_ba()

    def _cover(self, frames: list[int], t: int, tracks: dict) -> None:
        """Boxes of window frame ``t`` covered by the tracked point of a fruit landmark (one-to-one, Sec. 2.5).

        A box continues the previous frame's box of a fruit when they overlap (IoU >= 0.3 after moving the old box
        with the fruit's point). A point in a box that does not continue its own fruit's box, or, for a fruit that
        had no box in the previous frame, in a box that continues another fruit's, has left its fruit: the fruit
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
        0.3 after moving the old box by the landmark's point motion, or not at all when the point is not seen in
        both frames); one-to-one, best overlap first."""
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
        iou = box_iou(np.array(moved), B)
        out, used = {}, set()
        for k in np.lexsort((np.arange(iou.size), -iou.ravel())):
            i, j = divmod(int(k), iou.shape[1])
            if iou[i, j] < 0.3:
                break
            lid = prev[i][1]
            if lid not in out and j not in used:
                out[lid] = j
                used.add(j)
        return out

    def _carries_poses(self, lm: Landmark) -> bool:
        """Resection and bundle adjustment use corners and, unless ``fruits_carry_poses`` is off (it is needed
        without corners), the fruits whose point explains their observations to the pixel (not the loose ones)."""
        return not lm.fruit or (not lm.loose and len(lm.boxes) >= self.p.min_frames_per_fruit
                                and (self.p.fruits_carry_poses or self.p.generic_points == 0))

    def _sigma_px(self, lm: Landmark, f: int) -> float:
        """Noise of one observation: ~1 px for a tracked corner; for a fruit, a fraction of its box (the box centre
        or a point on the fruit's surface stands for the fruit's centre, and a partly occluded fruit's box centre
        moves over the fruit by up to half the box)."""
        b = lm.boxes.get(f) if lm.fruit else None
        if b is None:
            return 1.0
        return max(1.0, self.p.fruit_sigma_box_fraction * float(np.hypot(b[2] - b[0], b[3] - b[1])))

    # ------------------------------------------------------------------ association (Sec. 2.5, 2.6)

    def _associate(self, frames: list[int], tracks: dict) -> None:
        T = len(frames)
        vmin = self.p.min_visible_in_window
        for t in range(T):
            f = frames[t]
            B, _ = self.frame_boxes[f]
            if f not in self.assign:
                self.assign[f] = {}
                self._cover(frames, t, tracks)
            if len(B) == 0:
                continue
            taken = self.assign[f]
            uncovered = [b for b in range(len(B)) if b not in taken]
            if not uncovered:
                continue
            requery: list[int] = []
            # The point tracker lost a fruit that was in a box in the previous frame (a fruit at the image border,
            # a blurred or changed patch): the box overlapping its previous box most (IoU >= 0.3) continues it.
            prev_a, prev_b = self.assign.get(f - 1, {}), self.frame_boxes.get(f - 1, (np.zeros((0, 4)), None))[0]
            in_frame = set(taken.values())
            lost = [(b0, lid) for b0, lid in prev_a.items() if lid not in in_frame]
            if lost and uncovered:
                from ..geometry import box_iou

                iou = box_iou(prev_b[[b0 for b0, _ in lost]], B[uncovered])
                order = np.lexsort((np.arange(iou.size), -iou.ravel()))
                used_l, used_b = set(), set()
                for k in order:
                    i, j = divmod(int(k), iou.shape[1])
                    if iou[i, j] < 0.3:
                        break
                    if i in used_l or j in used_b:
                        continue
                    used_l.add(i)
                    used_b.add(j)
                    taken[uncovered[j]] = lost[i][1]
                    requery.append(lost[i][1])
                uncovered = [b for b in uncovered if b not in taken]
            if self.p.reidentify and f in self.poses and uncovered:
                in_frame = set(taken.values())
                cand = [lm for lm in self.landmarks.values()
                        if lm.fruit and lm.X is not None and lm.id not in in_frame]
                if cand:
                    X = np.array([lm.X for lm in cand])
                    uv, z = sfm.project_points(self.K, self.poses[f], X)
                    ok = z > 0
                    cidx = np.flatnonzero(ok)
                    for i, j in points_in_boxes(uv[cidx], B[uncovered]):
                        lm = cand[cidx[i]]
                        b = uncovered[j]
                        taken[b] = lm.id
                        requery.append(lm.id)
                        if lm.id not in self.cont and lm.id not in tracks:
                            self.stats["reidentified"] += 1
                uncovered = [b for b in uncovered if b not in taken]
            C = box_centers(B)
            rq_boxes = [b for b, lid in taken.items() if lid in requery]
            q = [(t, *C[b]) for b in rq_boxes] + [(t, *C[b]) for b in uncovered]
            if not q:
                continue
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
                if vis.sum() < vmin:
                    continue
                lm = self._new_landmark(True)
                tracks[lm.id] = (P[:, k].astype(np.float64), vis.copy())
                taken[b] = lm.id
                # Boxes of earlier window frames left uncovered that contain the new point (tracked backward).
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

    # ------------------------------------------------------------------ SfM

    def _resect(self, f: int, tracks: Optional[dict] = None, frames: Optional[list] = None,
                t: Optional[int] = None) -> bool:
        X, px = [], []
        ids = set(self.frame_obs.get(f, ()))
        if tracks is not None:
            ids |= set(tracks)
        for lid in sorted(ids):
            lm = self.landmarks[lid]
            if lm.X is None or not self._carries_poses(lm):
                continue
            if f in lm.obs:
                X.append(lm.X)
                px.append(lm.obs[f])
            elif tracks is not None and lm.id < 0 and lm.id in tracks and tracks[lm.id][1][t]:
                X.append(lm.X)
                px.append(tracks[lm.id][0][t])
        guess = None
        prev = [g for g in self.poses if g < f]
        if prev:
            guess = self.poses[max(prev)]
        res = None
        if len(X) >= self.p.min_pnp_inliers:
            res = sfm.solve_pnp(self.K, np.array(X), np.array(px), self.p.pnp_threshold_px, self.p.min_pnp_inliers,
                                guess, seed=self.p.seed + f)
        if res is None:
            return False
        self.poses[f] = res[0]
        return True

    def _try_initialize(self, frames: list[int]) -> None:
        """Two-view initialisation (Sec. 2.5.1) between the reference frame and the latest frame that shares enough
        tracks with it and moved enough; the reference moves on when too few of its tracks are left."""
        a = self.init_ref
        for b in reversed(frames):
            if b <= a:
                break
            common = [lm for lm in self.landmarks.values() if a in lm.obs and b in lm.obs]
            if len(common) < self.p.init_min_points:
                continue
            pa = np.array([lm.obs[a] for lm in common])
            pb = np.array([lm.obs[b] for lm in common])
            if np.median(np.linalg.norm(pb - pa, axis=1)) < self.p.init_min_parallax_px:
                break  # earlier frames moved even less
            res = sfm.two_view_init(self.K, pa, pb, self.p.essential_threshold_px, seed=self.p.seed)
            if res is None or res.inliers.sum() < self.p.init_min_points:
                continue
            ang = [sfm.ray_angle_deg([np.eye(4), res.T_b_from_a], res.X_a[i]) for i in np.flatnonzero(res.inliers)]
            if np.median(ang) < self.p.min_triangulation_angle_deg:
                continue
            self.poses[a] = np.eye(4)
            self.poses[b] = res.T_b_from_a
            for i in np.flatnonzero(res.inliers):
                common[i].X = res.X_a[i].copy()
            self.init_pair = (a, b)
            log.info("initialised from frames %d and %d: %d of %d points, median ray angle %.1f deg", a, b,
                     int(res.inliers.sum()), len(common), float(np.median(ang)))
            return
        alive = sum(1 for lm in self.landmarks.values() if a in lm.obs and lm.id in self.cont)
        if alive < self.p.init_min_points:
            self.init_ref = frames[-1]

    def _triangulate(self, recent: set | None = None) -> None:
        """Landmarks observed in the ``recent`` frames (all when None) that have no 3D point yet."""
        thr = self.p.triangulation_max_error_px
        if recent is None:
            ids = sorted(self.landmarks)
        else:
            ids = sorted(set().union(*(self.frame_obs.get(f, set()) for f in recent)))
        for lid in ids:
            lm = self.landmarks[lid]
            if lm.X is not None:
                continue
            fs = [f for f in lm.obs if f in self.poses]
            if len(fs) < 2:
                continue
            Ts = [self.poses[f] for f in fs]
            X = sfm.triangulate(self.K, Ts, np.array([lm.obs[f] for f in fs]))
            if np.isfinite(X).all():
                err, z = self._reprojection(X, fs, lm)
                angle = sfm.ray_angle_deg(Ts, X)
                if (z > 0).all() and err.max() < thr and angle >= self.p.min_triangulation_angle_deg:
                    lm.X = X  # explained to the pixel: one of the SfM's landmarks
                    continue
            if recent is not None and len(fs) == lm.tried:
                continue  # failed before with these observations: retried when it gains one
            lm.tried = len(fs)
            if lm.fruit:
                # A fruit's box centre that an occluder moved leaves the set: a loose point (re-identification and
                # joining only) when the rest is explained within the box-sized noise.
                fit = self._consistent_point(lm, fs, thr * np.array([self._sigma_px(lm, f) for f in fs]))
                if fit is not None:
                    lm.X, lm.loose = fit[0], True
                continue
            # A corner tracked across an occluding edge (a T-junction: leaf over background) slides once the edge
            # passes: the observations before it still give its point, those after leave the landmark.
            fit = self._consistent_point(lm, fs, np.full(len(fs), thr))
            if fit is not None and 2 * fit[1].sum() > len(fs):
                lm.X = fit[0]
                for f in np.array(fs)[~fit[1]]:
                    lm.obs.pop(int(f))
                    self.frame_obs[int(f)].discard(lm.id)
                self.stats["corner_observations_dropped"] = (self.stats.get("corner_observations_dropped", 0)
                                                             + int((~fit[1]).sum()))

    def _consistent_point(self, lm: Landmark, fs: list, lim: np.ndarray) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """DLT on the observations in the posed frames ``fs``, then again on those it explains (error below ``lim``
        px, in front of the camera), until the set stops changing; (X, explained (len(fs),) bool) when at least two
        remain and their rays span the minimum triangulation angle, else None."""
        use = np.ones(len(fs), bool)
        for _ in range(5):
            Ts = [self.poses[f] for f, u in zip(fs, use) if u]
            X = sfm.triangulate(self.K, Ts, np.array([lm.obs[f] for f, u in zip(fs, use) if u]))
            if not np.isfinite(X).all():
                return None
            err, z = self._reprojection(X, fs, lm)
            good = (err < lim) & (z > 0)
            if good.sum() < 2 or np.array_equal(good, use):
                break
            use = good
        if good.sum() < 2 or not np.array_equal(good, use):
            return None
        if sfm.ray_angle_deg(Ts, X) < self.p.min_triangulation_angle_deg:
            return None
        return X, good

    def _reprojection(self, X: np.ndarray, fs: list, lm: Landmark) -> tuple[np.ndarray, np.ndarray]:
        """Reprojection errors (px) and depths of one point in the posed frames ``fs``."""
        R = np.array([self.poses[f][:3, :3] for f in fs])
        t = np.array([self.poses[f][:3, 3] for f in fs])
        Xc = R @ X + t
        z = Xc[:, 2]
        zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
        uv = np.stack([self.K[0, 0] * Xc[:, 0] / zs + self.K[0, 2], self.K[1, 1] * Xc[:, 1] / zs + self.K[1, 2]], 1)
        return np.linalg.norm(uv - np.array([lm.obs[f] for f in fs]), axis=1), z

    def _ba(self, free_frames: set, max_eval: int) -> None:
        ids = sorted(set().union(*(self.frame_obs.get(f, set()) for f in free_frames)))
        lms = [lm for lm in (self.landmarks[i] for i in ids) if lm.X is not None and self._carries_poses(lm)]
        if not lms:
            return
        frames = sorted({f for lm in lms for f in lm.obs if f in self.poses})
        slot = {f: k for k, f in enumerate(frames)}
        cam, pt, px = [], [], []
        for j, lm in enumerate(lms):
            for f, x in lm.obs.items():
                if f in slot:
                    cam.append(slot[f])
                    pt.append(j)
                    px.append(x)
        fixed = [slot[f] for f in frames if f not in free_frames]
        anchor = None
        if not fixed:
            fixed = [0]
        if len(fixed) < 2:
            a, b = self.init_pair
            if a in slot and b in slot:
                d = np.linalg.norm(sfm_center(self.poses[a]) - sfm_center(self.poses[b]))
                anchor = (slot[a], slot[b], float(d))
                fixed = [slot[a]]
        res = sfm.bundle_adjust(self.K, np.array([self.poses[f] for f in frames]), np.array([lm.X for lm in lms]),
                                np.array(cam), np.array(pt), np.array(px), np.array(fixed), self.p.ba_loss,
                                self.p.ba_loss_scale_px, max_eval, anchor)
        for k, f in enumerate(frames):
            self.poses[f] = res.poses[k]
        for j, lm in enumerate(lms):
            lm.X = res.points[j]
        # Observations the solution cannot explain (beyond 3 robust scales: a point that slid along an edge, a box
        # cut by the image border) leave the problem; a landmark left with fewer than 2 loses its 3D point.
        err = np.linalg.norm(res.residuals_px, axis=1)
        bad = err > 3.0 * self.p.ba_loss_scale_px
        cam_a, pt_a = np.array(cam), np.array(pt)
        for k in np.flatnonzero(bad):
            lm = lms[pt_a[k]]
            f = frames[cam_a[k]]
            lm.obs.pop(f, None)
            self.frame_obs.get(f, set()).discard(lm.id)
        for j in np.unique(pt_a[bad]):
            lm = lms[j]
            if sum(1 for f in lm.obs if f in self.poses) < 2:
                lm.X = None
        self.stats["outlier_observations"] = self.stats.get("outlier_observations", 0) + int(bad.sum())
        self.ba_runs += 1
        log.debug("BA over %d frames (%d free), %d points, %d observations: rms %.2f -> %.2f px", len(frames),
                  len(frames) - len(fixed), len(lms), len(cam), res.initial_rms_px, res.final_rms_px)
        self.last_ba = res

    def _local_ba(self) -> None:
        n = self.p.ba_local_windows * (self.p.window_frames - 1) + 1
        posed = sorted(self.poses)
        free = set(posed[-n:])
        if self.init_pair and self.init_pair[0] in free:
            free.discard(self.init_pair[0])
        self._ba(free, self.p.ba_max_evaluations)

    # ------------------------------------------------------------------ the end (Sec. 2.7, 2.8)

    def finish(self) -> "VideoResult":
        if not self.initialized:
            raise SfmFailure(f"the reconstruction was never initialised: no pair of frames shared "
                             f"{self.p.init_min_points} tracked points with a median motion of "
                             f"{self.p.init_min_parallax_px:g} px (the camera must translate, not only turn)")
        with self._time("bundle_adjustment"):
            self._triangulate()
            a = self.init_pair[0]
            self._ba(set(self.poses) - {a}, self.p.ba_final_max_evaluations)
            for lm in self.landmarks.values():  # loose fruit points again from the final poses
                if lm.loose:
                    lm.X, lm.loose = None, False
            self._triangulate()
        with self._time("association"):
            if self.p.merge_fragments:
                self._merge_fragments()
        return self._result()

    def _merge_fragments(self) -> None:
        """Join fruit landmarks of one fruit: B into A when they are never in boxes of the same frame, A came first,
        and each one's 3D point projects, in the median of the other's frames, within the circle around the other's
        box (half its diagonal from its centre; a scale-free test: the fruit's centre lies on the fruit). B without
        a point is judged by A's projection alone. The closest such A takes B."""
        fruits = sorted((lm for lm in self.landmarks.values() if lm.fruit and lm.boxes), key=lambda l: min(l.boxes))
        joined = 0
        for lm_b in fruits[::-1]:
            if not any(f in self.poses for f in lm_b.boxes):
                continue
            first_b = min(lm_b.boxes)
            frames_b = set(lm_b.boxes)
            cand = [a for a in fruits if a is not lm_b and a.X is not None and a.boxes and min(a.boxes) <= first_b
                    and not (frames_b & set(a.boxes))]
            if not cand:
                continue
            score = self._box_distances(np.array([a.X for a in cand]), lm_b)  # A's point in B's boxes
            if lm_b.X is not None:
                back = np.array([self._box_distances(lm_b.X[None], a)[0] for a in cand])  # B's point in A's boxes
                # Both ways when both points are of one kind; else the strict point's projection decides (a loose
                # point stands for a fruit seen only in part: its boxes' centres wander over the fruit).
                loose_a = np.array([a.loose for a in cand])
                score = np.where(loose_a == lm_b.loose, np.maximum(score, back), np.where(loose_a, back, score))
            k = int(np.argmin(score))
            if score[k] <= 0.5:
                best = cand[k]
                best.boxes.update(lm_b.boxes)
                best.scores.update(lm_b.scores)
                best.obs.update({f: x for f, x in lm_b.obs.items() if f not in best.obs})
                for a in self.assign.values():
                    for b, lid in list(a.items()):
                        if lid == lm_b.id:
                            a[b] = best.id
                lm_b.boxes, lm_b.scores = {}, {}
                joined += 1
        self.stats["fragments_joined"] = joined

    def _box_distances(self, X: np.ndarray, lm: Landmark) -> np.ndarray:
        """``X (C,3)`` -> ``(C,)``: median over ``lm``'s posed frames of |projection - box centre| / box diagonal
        (inf behind the camera)."""
        fs = [f for f in lm.boxes if f in self.poses]
        if not fs:
            return np.full(len(X), np.inf)
        B = np.array([lm.boxes[f] for f in fs])
        R = np.array([self.poses[f][:3, :3] for f in fs])
        t = np.array([self.poses[f][:3, 3] for f in fs])
        Xc = np.einsum("fij,cj->cfi", R, X) + t[None]  # (C,F,3)
        z = Xc[..., 2]
        zs = np.where(z > 1e-9, z, 1e-9)
        uv = np.stack([self.K[0, 0] * Xc[..., 0] / zs + self.K[0, 2], self.K[1, 1] * Xc[..., 1] / zs + self.K[1, 2]],
                      axis=-1)
        c = np.stack([(B[:, 0] + B[:, 2]) / 2, (B[:, 1] + B[:, 3]) / 2], axis=1)
        diag = np.maximum(np.hypot(B[:, 2] - B[:, 0], B[:, 3] - B[:, 1]), 1.0)
        d = np.where(z > 0, np.linalg.norm(uv - c[None], axis=2) / diag[None], np.inf)
        return np.median(d, axis=1)

    def _result(self) -> "VideoResult":
        frames = self.frames_seen
        posed = sorted(self.poses)
        poses = np.zeros((len(frames), 4, 4))
        missing = 0
        for k, f in enumerate(frames):
            if f in self.poses:
                T = self.poses[f]
            else:
                missing += 1
                near = min(posed, key=lambda g: (abs(g - f), g))
                T = self.poses[near]
            poses[k] = np.linalg.inv(T)  # world_from_camera
        if missing:
            log.warning("%d of %d frames got no pose (resection failed); they carry the nearest frame's pose",
                        missing, len(frames))
        kept = [lm for lm in self.landmarks.values()
                if lm.fruit and len(lm.boxes) >= self.p.min_frames_per_fruit]
        dropped = sum(1 for lm in self.landmarks.values()
                      if lm.fruit and 0 < len(lm.boxes) < self.p.min_frames_per_fruit)
        generic = np.array([lm.X for lm in self.landmarks.values() if not lm.fruit and lm.X is not None]).reshape(-1, 3)
        return VideoResult(frames, poses, missing, kept, dropped, generic, dict(self.stats))


def sfm_center(T_cam_from_world: np.ndarray) -> np.ndarray:
    return -T_cam_from_world[:3, :3].T @ T_cam_from_world[:3, 3]


@dataclass
class VideoResult:
    frames: list  # sequence indices, in order
    T_world_from_cam: np.ndarray  # (F,4,4); world = camera frame of the initialisation's first frame
    frames_without_pose: int
    fruits: list  # kept fruit Landmarks (id, X (may be None), boxes per frame)
    fruits_dropped: int  # fruit landmarks in fewer than V_min boxes
    generic_points: np.ndarray  # (G,3) triangulated generic landmarks
    stats: dict

    def rescale(self, s: float) -> None:
        self.T_world_from_cam = self.T_world_from_cam.copy()
        self.T_world_from_cam[:, :3, 3] *= s
        self.generic_points = self.generic_points * s
        for lm in self.fruits:
            if lm.X is not None:
                lm.X = lm.X * s
