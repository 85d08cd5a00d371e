"""MOTChallenge text files (``frame, id, bb_left, bb_top, bb_width, bb_height, conf, x, y,
z``; 1-based frames and pixels) and the colour-only input of ``track-video``.

Boxes inside fruittrack are ``xyxy`` in 0-based pixels with x2/y2 exclusive (segmentation.base); a MOTChallenge
box is ``left = x1 + 1, top = y1 + 1, width = x2 - x1, height = y2 - y1``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional

import numpy as np

from ..errors import InputError


@dataclass(frozen=True)
class MotRows:
    """Rows of a MOTChallenge file: ``frame`` 1-based, ``ids`` (-1 for detections), ``boxes_xyxy`` 0-based."""

    frame: np.ndarray  # (R,) int
    ids: np.ndarray  # (R,) int
    boxes_xyxy: np.ndarray  # (R,4) float
    conf: np.ndarray  # (R,) float: detector score, or the GT flag (0 = ignore)
    cls: np.ndarray  # (R,) int (GT class; -1 when absent)

    def __len__(self) -> int:
        return len(self.frame)

    def in_frame(self, frame_1based: int) -> np.ndarray:
        return np.flatnonzero(self.frame == frame_1based)


def read_mot(path: str | Path, gt: bool = False) -> MotRows:
    """Read a MOTChallenge GT (>= 8 columns) or detection/tracker file (>= 7 columns); comma or whitespace."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise InputError(path, f"cannot read ({e.strerror}); expected a MOTChallenge text file") from None
    need = 8 if gt else 7
    rows = []
    for n, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            vals = [float(v) for v in parts]
        except ValueError:
            raise InputError(path, f"line {n}: expected numbers (frame, id, left, top, width, height, conf, ...)") \
                from None
        if len(vals) < need:
            raise InputError(path, f"line {n}: expected at least {need} columns (MOTChallenge "
                                   f"{'GT' if gt else 'detections'}), got {len(vals)}")
        rows.append(vals[:8] + [-1.0] * (8 - len(vals[:8])))
    a = np.array(rows, np.float64).reshape(-1, 8)
    if len(a) and (a[:, 0] < 1).any():
        raise InputError(path, "frames must be 1-based (MOTChallenge)")
    if len(a) and ((a[:, 4] < 0) | (a[:, 5] < 0)).any():
        raise InputError(path, "box width and height must be >= 0")
    boxes = np.c_[a[:, 2] - 1, a[:, 3] - 1, a[:, 2] - 1 + a[:, 4], a[:, 3] - 1 + a[:, 5]]
    return MotRows(a[:, 0].astype(np.int64), a[:, 1].astype(np.int64), boxes, a[:, 6], a[:, 7].astype(np.int64))


def format_mot(frame: np.ndarray, ids: np.ndarray, boxes_xyxy: np.ndarray, conf: np.ndarray,
               gt: bool = False, visibility: Optional[np.ndarray] = None) -> str:
    """Rows sorted by frame then id. GT rows: ``frame,id,left,top,w,h,flag,1,visibility``; others:
    ``frame,id,left,top,w,h,conf,-1,-1,-1``."""
    order = np.lexsort((ids, frame))
    out = []
    for k in order:
        x1, y1, x2, y2 = boxes_xyxy[k]
        head = f"{int(frame[k])},{int(ids[k])},{x1 + 1:.2f},{y1 + 1:.2f},{x2 - x1:.2f},{y2 - y1:.2f}"
        if gt:
            vis = 1.0 if visibility is None else float(visibility[k])
            out.append(f"{head},{int(conf[k])},1,{vis:.3f}\n")
        else:
            out.append(f"{head},{float(conf[k]):.4f},-1,-1,-1\n")
    return "".join(out)


# --------------------------------------------------------------------------------------------- colour input


class ColourFrames:
    """Colour frames of a sequence folder (``rgb/`` + ``params.yaml``; ``depth/`` is never read) or of a video file
    read with OpenCV (intrinsics from ``params``)."""

    def __init__(self, source: str | Path, params: Optional[str | Path] = None, max_frames: int = -1):
        from ..io import RGB_EXTS, read_params

        self.source = Path(source)
        self.is_video = self.source.is_file()
        if not self.source.exists():
            raise InputError(self.source, "missing; expected a sequence folder (rgb/, params.yaml) or a video file")
        params_path = Path(params) if params is not None else (
            self.source / "params.yaml" if not self.is_video else None)
        if params_path is None:
            raise InputError(self.source, "a video file needs --params FILE (params.yaml with width, height, "
                                          "intrinsics)")
        self.camera = read_params(params_path)
        if self.is_video:
            import cv2

            cap = cv2.VideoCapture(str(self.source))
            if not cap.isOpened():
                raise InputError(self.source, "unreadable video (expected a file OpenCV can decode)")
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            self.video_fps = float(cap.get(cv2.CAP_PROP_FPS)) or None
            cap.release()
            if n <= 0:
                raise InputError(self.source, "the video has no frames")
            self.stems = [f"{i:06d}" for i in range(n)]
            self._paths = None
        else:
            rgb_dir = self.source / "rgb"
            if not rgb_dir.is_dir():
                raise InputError(rgb_dir, "missing; expected a folder of colour images")
            self._paths = {p.stem: p for p in sorted(rgb_dir.iterdir()) if p.suffix.lower() in RGB_EXTS}
            if not self._paths:
                raise InputError(rgb_dir, "no colour images (expected <stem>.png or .jpg)")
            self.stems = sorted(self._paths)
            self.video_fps = None
        if max_frames is not None and max_frames > 0:
            self.stems = self.stems[:max_frames]

    def __len__(self) -> int:
        return len(self.stems)

    def __iter__(self) -> Iterator[tuple[int, str, np.ndarray]]:
        """(index, stem, rgb (H,W,3) uint8)."""
        from ..io import read_rgb

        if self.is_video:
            import cv2

            cap = cv2.VideoCapture(str(self.source))
            try:
                for i, stem in enumerate(self.stems):
                    ok, bgr = cap.read()
                    if not ok:
                        raise InputError(self.source, f"frame {i}: cannot decode")
                    yield i, stem, self._check(bgr[:, :, ::-1].copy(), f"frame {i}")
            finally:
                cap.release()
        else:
            for i, stem in enumerate(self.stems):
                yield i, stem, self._check(read_rgb(self._paths[stem]), self._paths[stem])

    def _check(self, img: np.ndarray, where) -> np.ndarray:
        h, w = img.shape[:2]
        if (w, h) != (self.camera.width, self.camera.height):
            raise InputError(Path(str(where)), f"expected {self.camera.width}x{self.camera.height} (params.yaml), "
                                               f"got {w}x{h}")
        return img
