"""``emulator`` segmenter: ground-truth instance masks degraded into YOLO-like detections.

What it emulates (Lobefaro et al. 2025, Table III: the authors' YOLO detects sweet peppers with precision ~0.9 and
recall ~0.5):

* misses: each fruit with at least ``min_visible_px`` visible pixels is detected with probability ``recall``
  (fruits below ``min_visible_px`` are never detected). A real detector misses a fruit for several frames in a row
  (the same occlusion, glare or viewpoint persists while the robot moves ~1.3 cm per frame), so misses are
  correlated in time: fruit f is detected in frame t when a smooth random signal g_f(t) (unit variance, squared-
  exponential correlation over ``miss_correlation_frames`` frames, drawn as random Fourier features seeded by
  (seed, f)) lies below the ``recall`` quantile. ``miss_correlation_frames = 0`` draws every frame independently;
* imprecise masks: each kept mask is eroded or dilated by a random 0..``mask_morph_px`` pixels (elliptical kernel; an
  erosion never removes more than half of the mask), as the coarse mask prototypes of YOLO-seg do;
* imprecise boxes: the box is the mask's box plus Gaussian jitter of ``box_jitter_px`` per coordinate;
* scores: true detections score in (0.5, 1), skewed high; false positives in (0.5, 0.8);
* false positives: Poisson(``false_positives_per_frame``) elliptical blobs of 8-30 px radius per frame, placed on
  non-fruit pixels, preferably green ones (leaves, as a sweet-pepper detector confuses green fruit with leaves).

Precision therefore depends on how many fruits a frame shows: precision = recall * N / (recall * N + rate) for N
detectable fruits per frame. The simulator's default row shows N ~ 15 (front and back row, >= 30 px), so a rate of
0.15 would give precision ~0.97; the EmulatorConfig default, ~0.8 per frame, gives the paper's ~0.9.

Deterministic: the random draws of a frame depend only on (seed, frame stem), through ``zlib.crc32`` of the stem,
and the detect/miss signal only on (seed, fruit id, frame index).
"""

from __future__ import annotations

import logging
import zlib
from pathlib import Path

import numpy as np

from ..errors import ConfigError, InputError
from ..config import EmulatorConfig
from ..io import Frame, read_label_png
from .base import Detections, boxes_from_windows, mask_windows

log = logging.getLogger(__name__)


class DetectorEmulator:
    """Ground truth of ``masks_dir/<stem>.png`` turned into noisy detections for every frame, with the settings of
    ``cfg`` (the one source of the defaults is :class:`fruittrack.config.EmulatorConfig`)."""

    def __init__(self, masks_dir: str | Path, cfg: EmulatorConfig):
        recall, false_positives_per_frame = cfg.recall, cfg.false_positives_per_frame
        mask_morph_px, box_jitter_px, min_visible_px = cfg.mask_morph_px, cfg.box_jitter_px, cfg.min_visible_px
        seed, miss_correlation_frames = cfg.seed, cfg.miss_correlation_frames
        self.masks_dir = Path(masks_dir)
        if not self.masks_dir.is_dir():
            raise InputError(self.masks_dir, "missing; expected a folder of instance-id PNGs named like the frames "
                                             "(the emulator degrades ground-truth masks)")
        if not 0.0 <= recall <= 1.0:
            raise ConfigError(f"segmentation.emulator.recall: expected a probability in [0, 1], got {recall!r}")
        if false_positives_per_frame < 0:
            raise ConfigError("segmentation.emulator.false_positives_per_frame: expected >= 0, "
                              f"got {false_positives_per_frame!r}")
        if mask_morph_px < 0 or box_jitter_px < 0 or min_visible_px < 0:
            raise ConfigError("segmentation.emulator: mask_morph_px, box_jitter_px and min_visible_px must be >= 0")
        self.recall = float(recall)
        self.fp_rate = float(false_positives_per_frame)
        self.morph = int(mask_morph_px)
        self.jitter = float(box_jitter_px)
        self.min_px = int(min_visible_px)
        self.seed = int(seed)
        if miss_correlation_frames < 0:
            raise ConfigError("segmentation.emulator.miss_correlation_frames: expected >= 0, "
                              f"got {miss_correlation_frames!r}")
        self.corr_frames = float(miss_correlation_frames)
        self._signals: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        from scipy.special import ndtri

        self._threshold = float(ndtri(self.recall)) if 0 < self.recall < 1 else (np.inf if self.recall >= 1 else -np.inf)
        self.class_names = {0: "fruit"}
        self._kernels = {}

    def _rng(self, stem: str) -> np.random.Generator:
        return np.random.default_rng([self.seed % (2**63), zlib.crc32(stem.encode("utf-8"))])

    def _detected(self, fid: int, t: int, keep_u: float) -> bool:
        """Whether fruit ``fid`` is detected in frame ``t`` (see the module docstring)."""
        if self.corr_frames <= 0:
            return keep_u < self.recall
        if fid not in self._signals:
            rng = np.random.default_rng([self.seed % (2**63), int(fid), 0x5EED])
            self._signals[fid] = (rng.normal(0.0, 1.0 / self.corr_frames, 64), rng.uniform(0, 2 * np.pi, 64))
        w, b = self._signals[fid]
        g = np.sqrt(2.0 / len(w)) * np.cos(w * t + b).sum()
        return bool(g < self._threshold)

    def _kernel(self, r: int) -> np.ndarray:
        import cv2

        if r not in self._kernels:
            self._kernels[r] = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        return self._kernels[r]

    def __call__(self, frame: Frame) -> Detections:
        import cv2

        path = self.masks_dir / f"{frame.stem}.png"
        if not path.is_file():
            raise InputError(path, "missing; expected an instance-id PNG for every frame (emulator segmenter)")
        labels = read_label_png(path)
        H, W = frame.depth_m.shape
        if labels.shape != (H, W):
            raise InputError(path, f"expected {W}x{H} like the frame, got {labels.shape[1]}x{labels.shape[0]}")
        rng = self._rng(frame.stem)
        ids = np.unique(labels)
        ids = ids[ids > 0]
        masks, scores = [], []
        # Draw a fixed number of values per fruit id so one fruit's fate does not depend on the others.
        for fid in ids:
            keep_u, morph_u, score_u = rng.random(3)
            m = labels == fid
            area = int(m.sum())
            if area < self.min_px or not self._detected(int(fid), frame.index, keep_u):
                continue
            k = int(np.floor(morph_u * (2 * self.morph + 1))) - self.morph if self.morph else 0
            m8 = m.astype(np.uint8)
            if k > 0:
                m2 = cv2.dilate(m8, self._kernel(k)) > 0
            elif k < 0:
                m2 = cv2.erode(m8, self._kernel(-k)) > 0
                r = -k - 1
                while m2.sum() < 0.5 * area and r > 0:  # never erode away more than half of the fruit
                    m2 = cv2.erode(m8, self._kernel(r)) > 0
                    r -= 1
                if m2.sum() < 0.5 * area:
                    m2 = m
            else:
                m2 = m
            masks.append(m2)
            scores.append(0.501 + 0.498 * (1 - (1 - score_u) ** 2))
        n_true = len(masks)
        # False positives on non-fruit pixels, preferably green (leaves).
        n_fp = int(rng.poisson(self.fp_rate))
        if n_fp:
            bg = labels == 0
            rgb = frame.rgb.astype(np.int16)
            green = bg & (rgb[:, :, 1] > rgb[:, :, 0] + 10) & (rgb[:, :, 1] > rgb[:, :, 2])
            cand = np.flatnonzero(green) if green.sum() > 200 else np.flatnonzero(bg)
            for _ in range(n_fp):
                cx_u, ax_u, ay_u, ang_u, sc_u = rng.random(5)
                if len(cand) == 0:
                    continue
                c = int(cand[int(cx_u * len(cand))])
                cy, cx = divmod(c, W)
                blob = np.zeros((H, W), np.uint8)
                cv2.ellipse(blob, (cx, cy), (int(8 + 22 * ax_u), int(8 + 22 * ay_u)), float(360 * ang_u), 0, 360, 1, -1)
                m = (blob > 0) & bg
                if m.sum() < max(self.min_px, 1):
                    continue
                masks.append(m)
                scores.append(0.501 + 0.3 * sc_u)
        if not masks:
            return Detections.empty(H, W)
        masks_a = np.stack(masks)
        windows = mask_windows(masks_a)
        boxes = boxes_from_windows(windows)
        if self.jitter > 0:
            boxes = boxes + rng.normal(0, self.jitter, size=boxes.shape).astype(np.float32)
            boxes[:, 0] = np.clip(boxes[:, 0], 0, W - 1)
            boxes[:, 1] = np.clip(boxes[:, 1], 0, H - 1)
            boxes[:, 2] = np.clip(np.maximum(boxes[:, 2], boxes[:, 0] + 1), 1, W)
            boxes[:, 3] = np.clip(np.maximum(boxes[:, 3], boxes[:, 1] + 1), 1, H)
        log.debug("%s: %d fruit(s) >= %d px, %d detected, %d false positive(s)", frame.stem, len(ids), self.min_px,
                  n_true, len(masks) - n_true)
        return Detections(masks_a, boxes.astype(np.float32), np.asarray(scores, np.float32),
                          np.zeros(len(masks), np.int32), dict(self.class_names), windows)
