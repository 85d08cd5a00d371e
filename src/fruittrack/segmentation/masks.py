"""``masks`` segmenter: instances from a folder of instance-id PNGs (ground truth or any external segmenter)."""

from __future__ import annotations

from pathlib import Path

from ..io import Frame, read_label_png
from ..errors import InputError
from .base import Detections, detections_from_label_image


class MaskFolderSegmenter:
    """Each id of ``<folder>/<stem>.png`` is one detection; the ids themselves are discarded."""

    thread_safe = True  # no state: frames may be read in any order, on several threads (session.run_session)

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError(self.folder, "missing; expected a folder of instance-id PNGs named like the frames")

    def __call__(self, frame: Frame) -> Detections:
        path = self.folder / f"{frame.stem}.png"
        if not path.is_file():
            raise InputError(path, "missing; expected an instance-id PNG for every frame")
        labels = read_label_png(path)
        if labels.shape != frame.depth_m.shape:
            h, w = frame.depth_m.shape
            raise InputError(path, f"expected {w}x{h} like the frame, got {labels.shape[1]}x{labels.shape[0]}")
        det, _ = detections_from_label_image(labels)
        return det
