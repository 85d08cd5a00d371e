"""The windowed track-query loop (the CoTracker fruit-tracking paper, Sec. 2.4-2.8 and Fig. 1): fruit tracks
(multi-object tracking of the detected boxes) and structure from motion from the same point tracks.

Per window of T frames (consecutive windows share one frame, so the first frame of a window always has a pose):

1. the points of the landmarks still tracked at the window's first frame, plus generic corners (Shi and Tomasi
   1994), are tracked through the window. Generic points are the extension of Sec. 4.1 ("a grid of arbitrary
   points ... supplementary tracks"): they carry the camera poses where fruits are few, and a frame without any box
   still gets a pose;
2. each window frame without a pose gets one by resection (PnP) from the triangulated landmarks it sees, frame by
   frame: the corners a posed frame gives enough parallax get a provisional point for the next frames' resection;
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
fruit (never in a box in the same frame, and one's 3D point projects into the other's boxes) are joined, then a
fruit that returned after an occlusion as a new landmark is re-identified (one sphere holds the boxes of both
landmarks, hardly larger than either's own), and fruit landmarks in fewer than V_min boxes are dropped. A fruit
id is a landmark id.

The state of one video is :class:`WindowedSfM` (this module: the window, steps 1 and 2, and the end); step 3 is in
association.py, the SfM of steps 2 and 4 in reconstruction.py, the joining in fragments.py.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ..errors import FruittrackError
from .association import BoxAssociation, box_centers, points_in_boxes  # noqa: F401  (points_in_boxes: public)
from .fragments import FragmentJoining
from .point_tracker import PointTracker
from .reconstruction import Reconstruction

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
    box_continuity_min_iou: float
    reidentify_returning: bool
    returning_max_growth: float
    seed: int = 0


class WindowedSfM(BoxAssociation, Reconstruction, FragmentJoining):
    """State of one video: landmarks, poses, box assignments. Feed windows with :meth:`process_window`, then call
    :meth:`finish`. The steps' methods come from the mixins (association, reconstruction, fragments)."""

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
        tracks = self._track_window(frames, grays)
        with self._time("sfm"):
            if self.initialized:
                self._resect_window(frames, tracks)
        with self._time("association"):
            self._associate(frames, tracks)
        self._record_fruit_observations(frames, tracks)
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

    def _track_window(self, frames: list[int], grays: list) -> dict:
        """Step 1: the points of the landmarks still tracked at the window's first frame plus new generic corners,
        tracked through the window; the corners' observations recorded. Returns {landmark id: (points (T,2),
        visible (T,))}."""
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
        return tracks

    def _record_fruit_observations(self, frames: list[int], tracks: dict) -> None:
        """The fruit observations of the window, once its boxes are assigned: the tracked point where the tracker
        still sees it (one fixed point of the fruit: consistent between views, unlike the centre of a box cut by the
        image border or an occluder), else the box centre (Sec. 2.7)."""
        for t, f in enumerate(frames):
            B, S = self.frame_boxes[f]
            C = box_centers(B) if len(B) else np.zeros((0, 2))
            for b, lid in self.assign.get(f, {}).items():
                lm = self.landmarks[lid]
                tr = tracks.get(lid)
                x = tr[0][t].copy() if tr is not None and tr[1][t] else C[b].copy()
                self._add_obs(lm, f, x)
                lm.boxes[f], lm.scores[f] = B[b].copy(), float(S[b])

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
            if self.p.reidentify_returning:
                self._join_returning()
        return self._result()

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
