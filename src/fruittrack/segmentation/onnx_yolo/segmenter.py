"""The ``onnx`` segmenter: an exported Ultralytics model run with onnxruntime, one frame -> :class:`Detections`."""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ...errors import ConfigError, ModelError
from ...io import Frame
from ..base import Detections
from . import model
from .decode import boxes_to_original, decode_candidates, select
from .letterbox import Letterbox, as_rgb, letterbox_image, letterbox_params
from .masks import MASK_MODES, masks_to_original

if TYPE_CHECKING:
    from ...config import OnnxConfig

log = logging.getLogger(__name__)


class YoloOnnxSegmenter:
    """Ultralytics YOLO segmentation/detection ONNX model -> :class:`Detections` per frame.

    ``conf_threshold``: a detection needs score ``>`` this (Ultralytics' predict default 0.25). ``iou_threshold``:
    NMS suppresses a box that overlaps a higher-scoring box of the same class by IoU ``>`` this (default 0.7).
    ``max_det``: most detections per frame. ``threads``: onnxruntime intra-op threads (0: onnxruntime's default,
    all cores). ``classes``: class names to keep (empty: all). ``mask_mode``: ``"polygon"`` (Ultralytics'
    ``masks.xy`` filled; default), ``"input"`` (its ``masks.data`` bitmaps resized) or ``"native"`` (its
    ``retina_masks=True``); see the package docstring.

    Stages, for callers that overlap them: :meth:`preprocess` (RGB -> tensor, letterbox), :meth:`infer` (= :meth:`run`
    + :meth:`postprocess`); ``__call__`` does both. ``last_timing`` holds the milliseconds of each stage of the
    latest frame.
    """

    def __init__(self, model_path: str | Path | None, cfg: "OnnxConfig"):
        """The model ``model_path`` with the settings of ``cfg`` (the one source of the defaults is
        :class:`fruittrack.config.OnnxConfig`; its model_path is not read here)."""
        conf_threshold, iou_threshold = cfg.conf_threshold, cfg.iou_threshold
        max_det, threads = cfg.max_det, cfg.threads
        classes, mask_mode = tuple(cfg.classes), cfg.mask_mode
        if model_path is None or str(model_path) == "":
            raise ConfigError("the onnx segmenter needs a model file: set segmentation.onnx.model_path "
                              "(e.g. --set segmentation.onnx.model_path=best.onnx)")
        if not 0.0 <= conf_threshold <= 1.0:
            raise ConfigError(f"conf_threshold must be in [0, 1], got {conf_threshold}")
        if not 0.0 <= iou_threshold <= 1.0:
            raise ConfigError(f"iou_threshold must be in [0, 1], got {iou_threshold}")
        if max_det < 1:
            raise ConfigError(f"max_det must be at least 1, got {max_det}")
        if mask_mode not in MASK_MODES:
            raise ConfigError(f"mask_mode must be one of {', '.join(MASK_MODES)}, got {mask_mode!r}")
        self.model_path = Path(model_path)
        self.conf_threshold = float(conf_threshold)
        self.iou_threshold = float(iou_threshold)
        self.max_det = int(max_det)
        self.threads = int(threads)
        self.mask_mode = mask_mode
        self.last_timing: dict[str, float] = {}

        self._session = model.open_session(self.model_path, self.threads)
        meta = self._session.get_modelmeta().custom_metadata_map or {}
        self.metadata = dict(meta)
        model.check_task(meta, self.model_path)
        self.stride = model.parse_stride(meta.get("stride"))
        self._names_meta = model.parse_names(meta.get("names"))
        self._end2end_meta = model.literal_bool(meta.get("end2end"))
        self._setup_input(model.parse_imgsz(meta.get("imgsz")))
        self._setup_outputs()
        self.class_names = self._resolve_names()
        self.classes = tuple(classes)
        self._class_ids = self._resolve_class_filter(self.classes)
        log.info("onnx model %s: input %dx%d (%s%s), layout %s, %d classes, %s", self.model_path, self.in_w,
                 self.in_h, "dynamic, " if self.dynamic else "", self.input_dtype.__name__, self._layout or "?",
                 len(self.class_names), "segmentation" if self.has_protos else "detection only")

    # ----------------------------------------------------------------------------------------- model set-up

    def _err(self, what: str) -> ModelError:
        return ModelError(f"{self.model_path}: {what}")

    def _setup_input(self, imgsz: tuple[int, int] | None) -> None:
        spec = model.input_spec(self._session, imgsz, self.stride, self.model_path)
        self.input_name, self.input_dtype, self.dynamic = spec.name, spec.dtype, spec.dynamic
        self.in_h, self.in_w = spec.h, spec.w

    def _setup_outputs(self) -> None:
        spec = model.output_spec(self._session, self.model_path)
        self.output_names = spec.names
        self._pred_idx, self._proto_idx, self.nm = spec.pred_idx, spec.proto_idx, spec.nm
        self.has_protos = self._proto_idx is not None
        self._layout: str | None = None
        self._nc: int | None = None
        d1, d2 = model.static_dim(spec.pred_shape[1]), model.static_dim(spec.pred_shape[2])
        if d1 is not None and d2 is not None:
            self._layout, self._nc = self._resolve_layout(d1, d2)
        elif self._end2end_meta and d2 is not None:
            self._layout, self._nc = self._resolve_layout(d1 or 0, d2)

    def _resolve_layout(self, d1: int, d2: int, in_hw: tuple[int, int] | None = None) -> tuple[str, int]:
        return model.resolve_layout(d1, d2, self.nm, self._names_meta, self._end2end_meta,
                                    in_hw or (self.in_h, self.in_w), self.model_path)

    def _resolve_names(self) -> dict[int, str]:
        if self._names_meta:
            return dict(self._names_meta)
        n = self._nc or 1
        return {i: str(i) for i in range(n)}

    def _resolve_class_filter(self, classes: tuple[str, ...]) -> np.ndarray | None:
        if not classes:
            return None
        by_name = {v: k for k, v in self.class_names.items()}
        unknown = [c for c in classes if str(c) not in by_name]
        if unknown:
            raise self._err(f"unknown class name(s) {', '.join(map(repr, unknown))}; the model's "
                            f"classes are: {', '.join(repr(v) for v in self.class_names.values())}")
        return np.array(sorted({by_name[str(c)] for c in classes}), dtype=np.int64)

    # ----------------------------------------------------------------------------------------- stages

    def letterbox(self, orig_h: int, orig_w: int) -> Letterbox:
        return letterbox_params(orig_h, orig_w, self.in_h, self.in_w, auto=self.dynamic, stride=self.stride)

    def preprocess(self, rgb: np.ndarray) -> tuple[np.ndarray, Letterbox]:
        """RGB uint8 (H,W,3) -> network input tensor (1,3,in_h,in_w) and the letterbox geometry."""
        rgb = as_rgb(rgb)
        lb = self.letterbox(*rgb.shape[:2])
        img = letterbox_image(rgb, lb)
        tensor = np.ascontiguousarray(img.transpose(2, 0, 1)[None]).astype(np.float32)
        tensor /= np.float32(255.0)
        if self.input_dtype is not np.float32:
            tensor = tensor.astype(self.input_dtype)
        return tensor, lb

    def run(self, tensor: np.ndarray) -> list[np.ndarray]:
        """onnxruntime forward pass; returns [pred, protos or None] as float32."""
        outs = self._session.run(self.output_names, {self.input_name: tensor})
        pred = np.asarray(outs[self._pred_idx], dtype=np.float32)
        protos = np.asarray(outs[self._proto_idx], dtype=np.float32) if self.has_protos else None
        return [pred, protos]

    def postprocess(self, outputs: list[np.ndarray], lb: Letterbox) -> Detections:
        """Raw outputs -> Detections at the original resolution."""
        pred, protos = outputs
        if pred.ndim != 3 or pred.shape[0] != 1:
            raise self._err(f"output0 has shape {list(pred.shape)}; expected [1,C,A]")
        layout, nc = self._layout, self._nc
        if layout is None:  # dynamic output shape: resolve on the first frame of each input size
            layout, nc = self._resolve_layout(pred.shape[1], pred.shape[2], (lb.in_h, lb.in_w))
        if protos is not None and (protos.ndim != 4 or protos.shape[1] != self.nm):
            raise self._err(f"mask prototypes have shape {list(protos.shape)}; expected [1,{self.nm},H/4,W/4]")
        candidates = decode_candidates(pred[0], layout, nc, self.nm, self.conf_threshold, self._class_ids)
        boxes, scores, cls, coeffs = select(*candidates, layout, self.iou_threshold, self.max_det)
        names = self.class_names
        if len(scores) == 0:
            det = Detections.empty(lb.orig_h, lb.orig_w)
            det.class_names = dict(names)
            return det
        boxes_orig = boxes_to_original(boxes, lb)
        masks, nonempty = masks_to_original(protos[0] if protos is not None else None, coeffs, boxes, boxes_orig,
                                            lb, self.mask_mode)
        # Ultralytics drops empty masks; a box that lies entirely in the letterbox pad (zero size once clipped to the
        # image) is dropped too: its mask would only be the clipped polygon's line on the image border.
        nonempty &= (boxes_orig[:, 2] > boxes_orig[:, 0]) & (boxes_orig[:, 3] > boxes_orig[:, 1])
        if not nonempty.all():
            log.debug("dropped %d detection(s) with an empty mask or box", int((~nonempty).sum()))
        det = Detections(masks, boxes_orig.astype(np.float32), scores.astype(np.float32),
                         cls.astype(np.int32), dict(names))
        return det if nonempty.all() else det.subset(nonempty)

    # ----------------------------------------------------------------------------------------- calls

    def infer(self, tensor: np.ndarray, meta: Letterbox, shape: tuple[int, int] | None = None) -> Detections:
        """Run the model on a preprocessed tensor and decode at the original resolution ``shape`` (h, w)."""
        if shape is not None and tuple(shape[:2]) != (meta.orig_h, meta.orig_w):
            raise ValueError(f"shape {tuple(shape[:2])} does not match the letterbox ({meta.orig_h}, {meta.orig_w})")
        t0 = time.perf_counter()
        outputs = self.run(tensor)
        t1 = time.perf_counter()
        det = self.postprocess(outputs, meta)
        t2 = time.perf_counter()
        self.last_timing.update(inference_ms=(t1 - t0) * 1e3, postprocess_ms=(t2 - t1) * 1e3)
        return det

    def __call__(self, frame: Frame | np.ndarray) -> Detections:
        rgb = frame.rgb if isinstance(frame, Frame) else frame
        t0 = time.perf_counter()
        tensor, lb = self.preprocess(rgb)
        self.last_timing = {"preprocess_ms": (time.perf_counter() - t0) * 1e3}
        return self.infer(tensor, lb)
