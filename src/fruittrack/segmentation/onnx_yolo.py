"""``onnx`` segmenter: Ultralytics YOLO instance segmentation (or detection) models exported to ONNX, run with
onnxruntime on the CPU, decoded exactly as Ultralytics' own predictor decodes them.

Decoding contract (Ultralytics 8.4; see docs/onnx.md):

* **Input** ``images`` ``[1,3,H,W]`` float32 (float16 if the graph's input type says so), RGB, ``/255``, no mean/std.
  The frame is letterboxed to ``H x W``: scale ``r = min(H/h0, W/w0)`` (up-scaling allowed), resize to
  ``round(w0 r) x round(h0 r)`` with bilinear interpolation, pad with grey 114, the odd pixel going to the
  bottom/right. Static models are padded to the full input size (``auto=False``); models with dynamic height/width
  are letterboxed to ``imgsz`` from the metadata with the minimal stride-multiple pad (``auto=True``), as Ultralytics
  does for them.
* **Outputs**, told apart by shape, the class count of the ``names`` metadata and the ``end2end`` metadata flag:

  ======================  ===========================  ===========================================================
  layout                  output0                      rows / columns
  ======================  ===========================  ===========================================================
  YOLOv8 / YOLO11 / 26    ``[1, 4+nc+nm, A]``          cx, cy, w, h (input pixels), nc class probabilities, nm
                                                       mask coefficients; score = max class probability
  YOLOv5-seg              ``[1, A, 5+nc+nm]``          cx, cy, w, h, objectness, nc class probabilities, nm
                                                       coefficients; candidates need obj > conf, score = obj*cls
  end-to-end (YOLO26)     ``[1, K, 6+nm]``             x1, y1, x2, y2, score, class, nm coefficients; no NMS
  ======================  ===========================  ===========================================================

  ``output1`` ``[1, nm, H/4, W/4]`` holds the mask prototypes. A model without it is a detection model: its masks are
  the filled boxes.
* **Selection**: candidates with score ``> conf_threshold``, optional class filter, at most 30000 by score, class-aware
  greedy NMS (boxes offset by ``class * 7680``, a box is suppressed by a higher-scoring one when their IoU is
  ``> iou_threshold``, exactly torchvision's rule), at most ``max_det`` kept.
* **Masks**: Ultralytics' default ``process_mask`` path in input space: mask logits ``coeffs @ protos``, bilinearly
  up-sampled (``align_corners=False``) to the input size, ``> 0``, cropped to the box in input pixels (columns
  ``x1 <= c < x2``, rows ``y1 <= r < y2``). Then, to the original resolution, by ``mask_mode``:

  - ``"polygon"`` (default): what Ultralytics hands its users as ``Results.masks.xy`` and what the seed reference
    code paints into its instance image: the external contours of the input-space mask (vertices at pixel indices),
    scaled to original pixels (pad removed, divided by the gain, clipped) and filled with ``cv2.fillPoly``;
  - ``"input"``: the input-space bitmap (``Results.masks.data``) resized to the original: each original pixel takes
    the input pixel under its centre;
  - ``"native"``: Ultralytics' ``retina_masks=True`` path: logits resampled straight at the original pixel centres
    (one bilinear tap through the letterbox), ``> 0``, cropped to the box in original pixels.

  Measured against Ultralytics' own predictions on the two orchard frames (mask areas from its ``masks.xy``
  polygons): ``polygon`` differs by at most 1.2 % per detection, ``input`` by up to +19 % and ``native`` by up to
  +32 % (the bitmaps keep the half input pixel all around that a polygon through boundary pixel centres cuts off;
  it matters most on small fruits). See docs/onnx.md. Only the box region is computed. Detections whose mask is
  empty, or whose box lies entirely in the letterbox pad, are dropped.
* **Boxes** back to original pixels: ``x = (x - pad_left) / (new_w / w0)``, ``y = (y - pad_top) / (new_h / h0)``,
  clipped to the image.

Throughput: :meth:`YoloOnnxSegmenter.preprocess` (letterbox) and :meth:`YoloOnnxSegmenter.infer` (onnxruntime +
decoding) can run in different threads; the pipeline reads and segments the next frames in a background thread
(``dataset.prefetch_frames``) while the current one is registered and mapped.
"""

from __future__ import annotations

import ast
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..errors import ConfigError, InputError, ModelError
from ..io import Frame
from .base import Detections
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ..config import OnnxConfig

log = logging.getLogger(__name__)

PAD_VALUE = 114
MAX_WH = 7680  # class offset of the batched NMS (Ultralytics' max_wh)
MAX_NMS = 30000  # most candidates passed to NMS (Ultralytics' max_nms)
MASK_MODES = ("polygon", "input", "native")
_BAD_TASKS = {"classify": "image classification", "pose": "pose estimation", "obb": "oriented-box detection",
              "semantic": "semantic segmentation"}


# --------------------------------------------------------------------------------------------- letterbox


@dataclass(frozen=True)
class Letterbox:
    """How an original image of ``orig_h x orig_w`` maps into the ``in_h x in_w`` network input."""

    orig_h: int
    orig_w: int
    in_h: int
    in_w: int
    new_h: int  # size of the resized image inside the input, before padding
    new_w: int
    top: int
    left: int

    @property
    def gain_x(self) -> float:
        return self.new_w / self.orig_w

    @property
    def gain_y(self) -> float:
        return self.new_h / self.orig_h


def letterbox_params(orig_h: int, orig_w: int, in_h: int, in_w: int, auto: bool = False,
                     stride: int = 32) -> Letterbox:
    """Ultralytics ``LetterBox(new_shape=(in_h, in_w), auto=auto, scaleup=True, center=True)`` geometry."""
    r = min(in_h / orig_h, in_w / orig_w)
    new_w, new_h = max(int(round(orig_w * r)), 1), max(int(round(orig_h * r)), 1)
    dw, dh = in_w - new_w, in_h - new_h
    if auto:
        dw, dh = dw % stride, dh % stride
    dw, dh = dw / 2, dh / 2
    top, bottom = int(round(dh - 0.1)), int(round(dh + 0.1))
    left, right = int(round(dw - 0.1)), int(round(dw + 0.1))
    return Letterbox(orig_h, orig_w, new_h + top + bottom, new_w + left + right, new_h, new_w, top, left)


def letterbox_image(rgb: np.ndarray, lb: Letterbox) -> np.ndarray:
    """Resize (bilinear) and pad with grey 114 into the ``lb.in_h x lb.in_w`` canvas (uint8, HWC)."""
    import cv2

    img = rgb
    if (lb.orig_w, lb.orig_h) != (lb.new_w, lb.new_h):
        img = cv2.resize(rgb, (lb.new_w, lb.new_h), interpolation=cv2.INTER_LINEAR)
    bottom = lb.in_h - lb.new_h - lb.top
    right = lb.in_w - lb.new_w - lb.left
    if lb.top or bottom or lb.left or right:
        img = cv2.copyMakeBorder(img, lb.top, bottom, lb.left, right, cv2.BORDER_CONSTANT,
                                 value=(PAD_VALUE, PAD_VALUE, PAD_VALUE))
    return img


# --------------------------------------------------------------------------------------------- NMS


def box_iou_one_to_many(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one ``xyxy`` box with many as torchvision computes it (no +1 pixel; a zero union gives NaN)."""
    from ..geometry import box_iou

    return box_iou(box[None], boxes, empty="nan")[0]


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy NMS with torchvision's semantics: visit boxes by decreasing score (ties: original order), keep a box
    unless a kept box overlaps it with IoU ``> iou_threshold``. Returns kept indices, highest score first."""
    order = np.argsort(-scores, kind="stable")
    boxes = boxes.astype(np.float64, copy=False)
    keep = []
    while order.size:
        i = order[0]
        keep.append(i)
        if order.size == 1:
            break
        iou = box_iou_one_to_many(boxes[i], boxes[order[1:]])
        order = order[1:][~(iou > iou_threshold)]  # NaN IoU (degenerate boxes) never suppresses
    return np.asarray(keep, dtype=np.int64)


def batched_nms(boxes: np.ndarray, scores: np.ndarray, classes: np.ndarray, iou_threshold: float,
                max_wh: float = MAX_WH) -> np.ndarray:
    """Class-aware NMS by the coordinate-offset trick of Ultralytics (``boxes + class * max_wh``)."""
    if len(boxes) == 0:
        return np.zeros(0, np.int64)
    offset = classes.astype(np.float64)[:, None] * max_wh
    return nms(boxes.astype(np.float64) + offset, scores, iou_threshold)


# --------------------------------------------------------------------------------------------- masks


def _bilinear_taps(src: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source taps of PyTorch's bilinear interpolation (align_corners=False) at source coordinates ``src``."""
    src = np.clip(src, 0.0, None)  # torch clamps negative source coordinates to 0
    i0 = np.minimum(np.floor(src).astype(np.int64), size - 1)
    i1 = np.minimum(i0 + 1, size - 1)
    w1 = (src - i0).astype(np.float32)
    w1[i0 == size - 1] = 0.0
    return i0, i1, w1


def _sample_bilinear(logits: np.ndarray, ys: np.ndarray, xs: np.ndarray) -> np.ndarray:
    """``logits`` (mh,mw) sampled bilinearly at the grid ``ys x xs`` (source pixel coordinates)."""
    mh, mw = logits.shape
    y0, y1, wy = _bilinear_taps(ys, mh)
    x0, x1, wx = _bilinear_taps(xs, mw)
    top = logits[y0]
    bot = logits[y1]
    top = top[:, x0] * (1 - wx) + top[:, x1] * wx
    bot = bot[:, x0] * (1 - wx) + bot[:, x1] * wx
    return top * (1 - wy)[:, None] + bot * wy[:, None]


def _crop_range(lo: float, hi: float, n: int) -> tuple[int, int]:
    """Integer pixels c with ``lo <= c < hi`` and ``0 <= c < n`` (Ultralytics' crop_mask rule), as [start, stop)."""
    start = max(int(np.ceil(lo)), 0)
    stop = min(int(np.ceil(hi)), n)
    return start, max(stop, start)


def _input_roi_mask(logits: np.ndarray, box_in: np.ndarray, lb: Letterbox) -> tuple[int, int, np.ndarray] | None:
    """Ultralytics ``process_mask(..., upsample=True)`` for one detection, restricted to its box: logits up-sampled
    bilinearly to the input size, ``> 0``, cropped to the box in input pixels. Returns (row0, col0, mask)."""
    mh, mw = logits.shape
    c0, c1 = _crop_range(box_in[0], box_in[2], lb.in_w)
    r0, r1 = _crop_range(box_in[1], box_in[3], lb.in_h)
    if c0 >= c1 or r0 >= r1:
        return None
    xs = (np.arange(c0, c1) + 0.5) * (mw / lb.in_w) - 0.5
    ys = (np.arange(r0, r1) + 0.5) * (mh / lb.in_h) - 0.5
    return r0, c0, _sample_bilinear(logits, ys, xs) > 0


def masks_to_original(protos: np.ndarray | None, coeffs: np.ndarray, boxes_in: np.ndarray,
                      boxes_orig: np.ndarray, lb: Letterbox, mode: str = "polygon") -> tuple[np.ndarray, np.ndarray]:
    """Binary masks (N, orig_h, orig_w) of the kept detections and whether each is non-empty; see the module
    docstring for the modes. Only each box's region is computed and written.

    Without prototypes (a detection model) each mask is its box in original pixels, cropped by the same rule.
    """
    import cv2

    n = len(boxes_in)
    H0, W0 = lb.orig_h, lb.orig_w
    out = np.zeros((n, H0, W0), dtype=bool)
    nonempty = np.zeros(n, dtype=bool)
    if n == 0:
        return out, nonempty
    if protos is None:
        for k in range(n):
            x0, x1 = _crop_range(boxes_orig[k, 0], boxes_orig[k, 2], W0)
            y0, y1 = _crop_range(boxes_orig[k, 1], boxes_orig[k, 3], H0)
            out[k, y0:y1, x0:x1] = True
            nonempty[k] = x1 > x0 and y1 > y0
        return out, nonempty
    nm, mh, mw = protos.shape
    logits = (coeffs.astype(np.float32) @ protos.reshape(nm, -1).astype(np.float32)).reshape(n, mh, mw)
    if mode == "input":
        # The input pixel under the centre of every original pixel (pad removed, resized to the original).
        cu = lb.left + np.floor((np.arange(W0) + 0.5) * lb.gain_x).astype(np.int64)
        rv = lb.top + np.floor((np.arange(H0) + 0.5) * lb.gain_y).astype(np.int64)
    canvas = np.zeros((H0, W0), np.uint8) if mode == "polygon" else None
    for k in range(n):
        if mode == "native":
            us0, us1 = _crop_range(boxes_orig[k, 0], boxes_orig[k, 2], W0)
            vs0, vs1 = _crop_range(boxes_orig[k, 1], boxes_orig[k, 3], H0)
            if us0 >= us1 or vs0 >= vs1:
                continue
            # original pixel centre -> input pixel coordinate -> proto pixel coordinate, one bilinear tap
            xi = (np.arange(us0, us1) + 0.5) * lb.gain_x - 0.5 + lb.left
            yi = (np.arange(vs0, vs1) + 0.5) * lb.gain_y - 0.5 + lb.top
            xs = (xi + 0.5) * (mw / lb.in_w) - 0.5
            ys = (yi + 0.5) * (mh / lb.in_h) - 0.5
            m = _sample_bilinear(logits[k], ys, xs) > 0
            out[k, vs0:vs1, us0:us1] = m
            nonempty[k] = m.any()
            continue
        roi = _input_roi_mask(logits[k], boxes_in[k], lb)
        if roi is None:
            continue
        r0, c0, m = roi
        if mode == "input":
            us = np.flatnonzero((cu >= c0) & (cu < c0 + m.shape[1]))
            vs = np.flatnonzero((rv >= r0) & (rv < r0 + m.shape[0]))
            if len(us) and len(vs):
                mo = m[rv[vs] - r0][:, cu[us] - c0]
                out[k, vs[0]:vs[-1] + 1, us[0]:us[-1] + 1] = mo
                nonempty[k] = mo.any()
            continue
        # polygon: Ultralytics Results.masks.xy (external contours of the input-space mask, vertices at pixel
        # indices, scaled to the original image and clipped), filled at the original resolution.
        if not m.any():
            continue
        contours = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE,
                                    offset=(c0, r0))[0]
        polys = []
        for c in contours:
            pts = c.reshape(-1, 2).astype(np.float64)
            pts[:, 0] = ((pts[:, 0] - lb.left) / lb.gain_x).clip(0, W0)
            pts[:, 1] = ((pts[:, 1] - lb.top) / lb.gain_y).clip(0, H0)
            polys.append(np.round(pts).astype(np.int32).reshape(-1, 1, 2))
        x0, y0 = (min(int(p[:, 0, i].min()) for p in polys) for i in (0, 1))
        x1, y1 = (max(int(p[:, 0, i].max()) for p in polys) + 1 for i in (0, 1))
        x1, y1 = min(x1, W0), min(y1, H0)
        sub = canvas[y0:y1, x0:x1]
        sub[:] = 0
        cv2.fillPoly(sub, polys, 1, offset=(-x0, -y0))
        out[k, y0:y1, x0:x1] = sub.astype(bool)
        nonempty[k] = sub.any()
    return out, nonempty


# --------------------------------------------------------------------------------------------- metadata


def _parse_names(raw: str | None) -> dict[int, str] | None:
    if raw is None:
        return None
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        log.warning("model metadata 'names' is not a Python literal (%.60s); using class indices", raw)
        return None
    if isinstance(value, (list, tuple)):
        return {i: str(v) for i, v in enumerate(value)}
    if isinstance(value, dict):
        try:
            names = {int(k): str(v) for k, v in value.items()}
        except (TypeError, ValueError):
            log.warning("model metadata 'names' has non-integer keys; using class indices")
            return None
        if sorted(names) != list(range(len(names))):
            log.warning("model metadata 'names' keys are not 0..n-1; using class indices")
            return None
        return dict(sorted(names.items()))
    log.warning("model metadata 'names' is neither a list nor a dict; using class indices")
    return None


def _parse_imgsz(raw: str | None) -> tuple[int, int] | None:
    if raw is None:
        return None
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        return None
    if isinstance(value, int):
        return value, value
    if isinstance(value, (list, tuple)) and len(value) in (1, 2) and all(isinstance(v, int) for v in value):
        return (value[0], value[0]) if len(value) == 1 else (value[0], value[1])
    return None


def _static(dim) -> int | None:
    return dim if isinstance(dim, int) and dim > 0 else None


def _literal_bool(raw: str | None) -> bool | None:
    if raw is None:
        return None
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        return None
    return value if isinstance(value, bool) else None


# --------------------------------------------------------------------------------------------- segmenter


class YoloOnnxSegmenter:
    """Ultralytics YOLO segmentation/detection ONNX model -> :class:`Detections` per frame.

    ``conf_threshold``: a detection needs score ``>`` this (Ultralytics' predict default 0.25). ``iou_threshold``:
    NMS suppresses a box that overlaps a higher-scoring box of the same class by IoU ``>`` this (default 0.7).
    ``max_det``: most detections per frame. ``threads``: onnxruntime intra-op threads (0: onnxruntime's default,
    all cores). ``classes``: class names to keep (empty: all). ``mask_mode``: ``"polygon"`` (Ultralytics'
    ``masks.xy`` filled; default), ``"input"`` (its ``masks.data`` bitmaps resized) or ``"native"`` (its
    ``retina_masks=True``); see the module docstring.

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

        self._session = self._open_session()
        meta = self._session.get_modelmeta().custom_metadata_map or {}
        self.metadata = dict(meta)
        task = meta.get("task")
        if task in _BAD_TASKS:
            raise ModelError(f"{self.model_path}: a {_BAD_TASKS[task]} model (metadata task={task!r}); "
                             "expected a YOLO instance segmentation (task=segment) or detection (task=detect) model")
        try:
            self.stride = int(meta.get("stride", 32))
        except ValueError:
            self.stride = 32
        self._names_meta = _parse_names(meta.get("names"))
        self._end2end_meta = _literal_bool(meta.get("end2end"))
        self._setup_input(_parse_imgsz(meta.get("imgsz")))
        self._setup_outputs()
        self.class_names = self._resolve_names()
        self.classes = tuple(classes)
        self._class_ids = self._resolve_class_filter(self.classes)
        log.info("onnx model %s: input %dx%d (%s%s), layout %s, %d classes, %s", self.model_path, self.in_w,
                 self.in_h, "dynamic, " if self.dynamic else "", self.input_dtype.__name__, self._layout or "?",
                 len(self.class_names), "segmentation" if self.has_protos else "detection only")

    # ----------------------------------------------------------------------------------------- model set-up

    def _open_session(self):
        p = self.model_path
        if not p.is_file():
            raise InputError(p, "missing; expected an ONNX model file (export one with "
                                "`yolo export model=best.pt format=onnx`, see docs/onnx.md)")
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = max(self.threads, 0)
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        # Worker threads sleep instead of spin-waiting between runs: the rest of the pipeline (and the prefetch
        # thread) share the same few cores. Measured under load on 2 cores: ~40 % less wall time per frame.
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            return ort.InferenceSession(str(p), sess_options=so, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own pybind exception types
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise InputError(p, f"not a loadable ONNX model ({first[:300]})") from None

    def _err(self, what: str) -> ModelError:
        return ModelError(f"{self.model_path}: {what}")

    def _setup_input(self, imgsz: tuple[int, int] | None) -> None:
        inputs = self._session.get_inputs()
        if len(inputs) != 1:
            raise self._err(f"expected one image input, the model has {len(inputs)}")
        inp = inputs[0]
        self.input_name = inp.name
        shape = list(inp.shape)
        if len(shape) != 4 or (_static(shape[1]) not in (None, 3)):
            raise self._err(f"expected an image input [1,3,H,W], got {inp.name} {shape}")
        if _static(shape[0]) not in (None, 1):
            raise self._err(f"input batch size is {shape[0]}; export with batch=1")
        if inp.type == "tensor(float16)":
            self.input_dtype = np.float16
        elif inp.type == "tensor(float)":
            self.input_dtype = np.float32
        else:
            raise self._err(f"input type {inp.type} is not supported; expected float32 or float16")
        h, w = _static(shape[2]), _static(shape[3])
        self.dynamic = h is None or w is None
        if self.dynamic:
            if imgsz is None:
                raise self._err(f"input size is dynamic ({shape}) and the metadata has no imgsz; "
                                "export with a fixed imgsz (dynamic=False)")
            h, w = imgsz
        elif imgsz is not None and tuple(imgsz) != (h, w):
            log.warning("%s: metadata imgsz %s differs from the input shape %dx%d; using the input shape",
                        self.model_path, imgsz, h, w)
        s = self.stride
        if h < s or w < s or h % s or w % s:
            raise self._err(f"input size {h}x{w} is not a positive multiple of the model stride {s}")
        self.in_h, self.in_w = int(h), int(w)

    def _setup_outputs(self) -> None:
        outs = self._session.get_outputs()
        self.output_names = [o.name for o in outs]
        ranks = [len(o.shape) for o in outs]
        if len(outs) == 2 and sorted(ranks) == [3, 4]:
            self._pred_idx, self._proto_idx = ranks.index(3), ranks.index(4)
            self.nm = _static(outs[self._proto_idx].shape[1])
            if self.nm is None:
                raise self._err("the mask prototype output has a dynamic channel count")
        elif len(outs) == 1 and ranks == [3]:
            self._pred_idx, self._proto_idx, self.nm = 0, None, 0
        else:
            desc = ", ".join(f"{o.name} {list(o.shape)}" for o in outs)
            raise self._err(f"not a YOLO segmentation or detection model: expected output0 [1,C,A] (+ mask "
                            f"prototypes [1,32,H/4,W/4] for segmentation), got {desc}")
        self.has_protos = self._proto_idx is not None
        pshape = outs[self._pred_idx].shape
        if _static(pshape[0]) not in (None, 1):
            raise self._err(f"output batch size is {pshape[0]}; export with batch=1")
        self._layout: str | None = None
        self._nc: int | None = None
        d1, d2 = _static(pshape[1]), _static(pshape[2])
        if d1 is not None and d2 is not None:
            self._layout, self._nc = self._resolve_layout(d1, d2)
        elif self._end2end_meta and d2 is not None:
            self._layout, self._nc = self._resolve_layout(d1 or 0, d2)

    def _anchor_count(self, h: int, w: int) -> int:
        return sum((h // s) * (w // s) for s in (8, 16, 32))

    def _resolve_layout(self, d1: int, d2: int, in_hw: tuple[int, int] | None = None) -> tuple[str, int]:
        """('v8' | 'v5' | 'e2e', number of classes) from output0 [1, d1, d2]."""
        nm = self.nm
        nc = len(self._names_meta) if self._names_meta else None
        h, w = in_hw or (self.in_h, self.in_w)
        v5_anchors = 3 * self._anchor_count(h, w)
        names_txt = f"{nc} class name(s) in the metadata" if nc else "no class names in the metadata"
        expected = (f"[1,4+nc+{nm},A] (YOLOv8/11/26), [1,A,5+nc+{nm}] (YOLOv5) or [1,K,6+{nm}] (end-to-end), "
                    f"with {names_txt}")
        if self._end2end_meta:
            if d2 == 6 + nm:
                return "e2e", nc or 0
            raise self._err(f"metadata says end2end but output0 is [1,{d1},{d2}]; expected [1,K,{6 + nm}]")
        if nc:
            if d1 == 4 + nc + nm:
                return "v8", nc
            if d2 == 5 + nc + nm and (d1 == v5_anchors or d2 != 6 + nm):
                return "v5", nc
            if d2 == 6 + nm and self._end2end_meta is not False:
                return "e2e", nc
            if d2 == 5 + nc + nm:
                return "v5", nc
            raise self._err(f"output0 [1,{d1},{d2}] does not fit a YOLO {'segmentation' if nm else 'detection'} "
                            f"head: expected {expected}")
        # No names: infer the class count from the shape.
        if d2 == 6 + nm and d1 != v5_anchors and self._end2end_meta is not False:
            return "e2e", 0
        if d1 < d2 and d1 - 4 - nm >= 1:
            return "v8", d1 - 4 - nm
        if d1 > d2 and d2 - 5 - nm >= 1:
            return "v5", d2 - 5 - nm
        raise self._err(f"output0 [1,{d1},{d2}] does not fit a YOLO head: expected {expected}")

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
            raise ModelError(f"{self.model_path}: unknown class name(s) {', '.join(map(repr, unknown))}; the model's "
                             f"classes are: {', '.join(repr(v) for v in self.class_names.values())}")
        return np.array(sorted({by_name[str(c)] for c in classes}), dtype=np.int64)

    # ----------------------------------------------------------------------------------------- stages

    def letterbox(self, orig_h: int, orig_w: int) -> Letterbox:
        return letterbox_params(orig_h, orig_w, self.in_h, self.in_w, auto=self.dynamic, stride=self.stride)

    def preprocess(self, rgb: np.ndarray) -> tuple[np.ndarray, Letterbox]:
        """RGB uint8 (H,W,3) -> network input tensor (1,3,in_h,in_w) and the letterbox geometry."""
        rgb = _as_rgb(rgb)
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
        boxes, scores, cls, coeffs = self._decode(pred[0], layout, nc)
        if layout != "e2e":
            if len(scores) > MAX_NMS:
                top = np.argsort(-scores, kind="stable")[:MAX_NMS]
                boxes, scores, cls, coeffs = boxes[top], scores[top], cls[top], coeffs[top]
            keep = batched_nms(boxes, scores, cls, self.iou_threshold)[: self.max_det]
        else:
            keep = np.argsort(-scores, kind="stable")[: self.max_det]
        boxes, scores, cls, coeffs = boxes[keep], scores[keep], cls[keep], coeffs[keep]
        names = self.class_names
        if len(keep) == 0:
            det = Detections.empty(lb.orig_h, lb.orig_w)
            det.class_names = dict(names)
            return det
        boxes_orig = boxes.astype(np.float64).copy()
        boxes_orig[:, [0, 2]] = (boxes_orig[:, [0, 2]] - lb.left) / lb.gain_x
        boxes_orig[:, [1, 3]] = (boxes_orig[:, [1, 3]] - lb.top) / lb.gain_y
        boxes_orig[:, [0, 2]] = boxes_orig[:, [0, 2]].clip(0, lb.orig_w)
        boxes_orig[:, [1, 3]] = boxes_orig[:, [1, 3]].clip(0, lb.orig_h)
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

    def _decode(self, p: np.ndarray, layout: str, nc: int):
        """Candidates above the confidence threshold: boxes xyxy (input px), scores, classes, mask coefficients."""
        nm, conf = self.nm, self.conf_threshold
        if layout == "v8":
            cls_scores = p[4:4 + nc]
            best = cls_scores.max(axis=0)
            idx = np.flatnonzero(best > conf)
            scores = best[idx]
            cls = cls_scores[:, idx].argmax(axis=0)
            xywh = p[:4, idx].T
            coeffs = p[4 + nc:4 + nc + nm, idx].T
            boxes = _xywh2xyxy(xywh)
        elif layout == "v5":
            obj = p[:, 4]
            idx = np.flatnonzero(obj > conf)
            cand = p[idx]
            cls_scores = cand[:, 5:5 + nc] * cand[:, 4:5]
            cls = cls_scores.argmax(axis=1)
            scores = cls_scores[np.arange(len(idx)), cls]
            ok = scores > conf
            cand, cls, scores = cand[ok], cls[ok], scores[ok]
            boxes = _xywh2xyxy(cand[:, :4])
            coeffs = cand[:, 5 + nc:5 + nc + nm]
        else:  # e2e
            ok = p[:, 4] > conf
            cand = p[ok]
            boxes = cand[:, :4].copy()
            scores = cand[:, 4]
            cls = np.round(cand[:, 5]).astype(np.int64)
            coeffs = cand[:, 6:6 + nm]
        cls = cls.astype(np.int64)
        if self._class_ids is not None:
            ok = np.isin(cls, self._class_ids)
            boxes, scores, cls, coeffs = boxes[ok], scores[ok], cls[ok], coeffs[ok]
        return (boxes.astype(np.float32), scores.astype(np.float32), cls,
                np.ascontiguousarray(coeffs, dtype=np.float32).reshape(len(scores), nm))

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


def _xywh2xyxy(xywh: np.ndarray) -> np.ndarray:
    out = np.empty_like(xywh)
    half = xywh[:, 2:4] / 2
    out[:, :2] = xywh[:, :2] - half
    out[:, 2:] = xywh[:, :2] + half
    return out


def _as_rgb(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8:
        raise ValueError(f"expected an RGB uint8 image, got dtype {rgb.dtype}")
    if rgb.ndim == 2:
        return np.repeat(rgb[:, :, None], 3, axis=2)
    if rgb.ndim == 3 and rgb.shape[2] == 4:
        return np.ascontiguousarray(rgb[:, :, :3])
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an RGB image (H,W,3), got shape {rgb.shape}")
    return rgb
