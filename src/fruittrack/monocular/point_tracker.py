"""Point trackers behind one interface: a window of T grey frames, queries ``(t, x, y)``, tracks out.

The interface is CoTracker's (Karaev et al. 2024) as used for fruit tracking by the CoTracker fruit-tracking paper
(Multi-fruit tracking and 3-D structure recovery via CoTracker, Sec. 2.3): the tracker receives the T frames of a
short window and an ``(N,3)`` query array of rows ``(t, x, y)`` (a point seen at ``(x, y)`` in window frame ``t``)
and returns the ``(T,N,2)`` positions of every point in every window frame with a ``(T,N)`` visibility flag. A
learned tracker exported to ONNX fits the same two calls (``set_window``, ``track``).

The default, :class:`LucasKanadeTracker`, is OpenCV's pyramidal Lucas-Kanade flow (Bouguet 2001) chained frame to
frame from each query's frame forward to the window's end and backward to its start. A step is accepted only when
tracking the new point back lands within ``fb_threshold_px`` of where it started (the forward-backward check of
Kalal et al. 2010); after the first rejected step the point is invisible for the rest of that direction (Lucas-
Kanade has no way to find a point again).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class PointTracker(Protocol):
    def set_window(self, frames_gray: list) -> None:
        """The window's frames, (H,W) uint8 each, in time order."""

    def track(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``queries (N,3)`` rows ``(t, x, y)`` -> ``points (T,N,2)`` float32 pixels, ``visible (T,N)`` bool."""


class LucasKanadeTracker:
    """Pyramidal Lucas-Kanade with a forward-backward check (see the module docstring)."""

    def __init__(self, window_px: int, levels: int, fb_threshold_px: float, max_iterations: int,
                 epsilon_px: float, min_eigenvalue: float):
        if window_px < 3 or levels < 0 or fb_threshold_px <= 0 or max_iterations < 1:
            raise ValueError("LK tracker: window_px >= 3, levels >= 0, fb_threshold_px > 0, max_iterations >= 1")
        self.win = (int(window_px), int(window_px))
        self.levels = int(levels)
        self.fb = float(fb_threshold_px)
        self.criteria = (3, int(max_iterations), float(epsilon_px))  # COUNT | EPS
        self.min_eig = float(min_eigenvalue)
        self._frames: list = []
        self._pyr: list = []

    def set_window(self, frames_gray: list) -> None:
        # OpenCV 5's Python binding takes images, not prebuilt pyramids: each step builds its two pyramids.
        self._pyr = [np.ascontiguousarray(f) for f in frames_gray]
        self._frames = self._pyr
        self._shape = frames_gray[0].shape[:2] if frames_gray else (0, 0)

    def _step(self, a: int, b: int, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        import cv2

        p0 = pts.reshape(-1, 1, 2).astype(np.float32)
        kw = dict(winSize=self.win, maxLevel=self.levels, criteria=self.criteria, minEigThreshold=self.min_eig)
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(self._pyr[a], self._pyr[b], p0, None, **kw)
        p0b, st2, _ = cv2.calcOpticalFlowPyrLK(self._pyr[b], self._pyr[a], p1, None, **kw)
        p1, p0b = p1.reshape(-1, 2), p0b.reshape(-1, 2)
        h, w = self._shape
        ok = ((st1.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm(p0b - pts, axis=1) < self.fb)
              & (p1[:, 0] >= 0) & (p1[:, 1] >= 0) & (p1[:, 0] <= w - 1) & (p1[:, 1] <= h - 1))
        return p1, ok

    def track(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q = np.asarray(queries, np.float64).reshape(-1, 3)
        T, N = len(self._frames), len(q)
        points = np.full((T, N, 2), np.nan, np.float32)
        visible = np.zeros((T, N), bool)
        if N == 0 or T == 0:
            return points, visible
        tq = q[:, 0].astype(int)
        if tq.min() < 0 or tq.max() >= T:
            raise ValueError(f"query frames must lie in 0..{T - 1}")
        points[tq, np.arange(N)] = q[:, 1:]
        visible[tq, np.arange(N)] = True
        for direction in (1, -1):
            alive = np.zeros(N, bool)
            ts = range(0, T - 1) if direction == 1 else range(T - 1, 0, -1)
            for t in ts:
                alive |= tq == t
                idx = np.flatnonzero(alive)
                if len(idx) == 0:
                    continue
                p1, ok = self._step(t, t + direction, points[t, idx].astype(np.float64))
                good = idx[ok]
                points[t + direction, good] = p1[ok]
                visible[t + direction, good] = True
                alive[idx[~ok]] = False
        return points, visible
