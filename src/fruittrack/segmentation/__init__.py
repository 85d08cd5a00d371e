"""Per-frame fruit instance segmentation behind one interface (see base.py)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from .base import Detections, Segmenter

if TYPE_CHECKING:
    from ..config import SegmentationConfig
    from ..io import Sequence

__all__ = ["Detections", "Segmenter", "make_segmenter"]


def make_segmenter(cfg: "SegmentationConfig", sequence: "Sequence") -> Segmenter:
    """Factory: the only place that turns the segmentation config into a segmenter."""
    masks_dir = Path(cfg.masks_dir) if cfg.masks_dir else sequence.masks_dir
    if cfg.method == "masks":
        from .masks import MaskFolderSegmenter

        return MaskFolderSegmenter(masks_dir)
    if cfg.method == "emulator":
        from .emulator import DetectorEmulator

        e = cfg.emulator
        return DetectorEmulator(masks_dir, recall=e.recall, false_positives_per_frame=e.false_positives_per_frame,
                                mask_morph_px=e.mask_morph_px, box_jitter_px=e.box_jitter_px,
                                min_visible_px=e.min_visible_px, seed=e.seed,
                                miss_correlation_frames=e.miss_correlation_frames)
    if cfg.method == "color":
        from .color import ColorSegmenter

        c = cfg.color
        return ColorSegmenter(min_saturation=c.min_saturation, min_value=c.min_value, min_area_px=c.min_area_px,
                              split_touching=c.split_touching, hue_max_deg=c.hue_max_deg,
                              hue_wrap_min_deg=c.hue_wrap_min_deg, open_px=c.open_px, close_px=c.close_px,
                              neck_ratio=c.neck_ratio)
    if cfg.method == "onnx":
        from .onnx_yolo import YoloOnnxSegmenter

        o = cfg.onnx
        return YoloOnnxSegmenter(o.model_path, conf_threshold=o.conf_threshold, iou_threshold=o.iou_threshold,
                                 max_det=o.max_det, threads=o.threads, classes=tuple(o.classes),
                                 mask_mode=o.mask_mode)
    raise ValueError(f"unknown segmenter {cfg.method!r}")
