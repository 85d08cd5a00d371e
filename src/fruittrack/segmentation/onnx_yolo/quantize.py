"""``fruittrack quantize``: a faster copy of a YOLO-seg ONNX model for the CPU (issue 19).

Two independent speed-ups, each measured against the FP32 model's own predictions in
``benchmarks/bench_onnx_speedups.py`` (results/onnx_speedups.md):

* **INT8** with ``onnxruntime.quantization``: ``static`` (QDQ format, activations calibrated on letterboxed frames
  of the user's own sequence; per-channel weights) or ``dynamic`` (weights only, activations quantised at run
  time; no calibration frames, but onnxruntime's dynamic conv kernels are slower than FP32 on x86). Static keeps
  FP32 the decode after the last convolutions (:func:`decode_tail`) and, by default, the first convolution and the
  last one before each output (:func:`first_last_convs`): quantised, those two ends are what pushes the class
  scores just above the threshold below it.
* **Input size** (off unless asked for): an Ultralytics export letterboxes every frame into a square, e.g. a 640x480
  frame into 640x640 with 160 grey rows. ``fit_input_to_frames`` rewrites the graph's input to the frames' aspect
  (640x480: a quarter less compute at the same scale); ``min_fruit_px`` additionally scales the input down as long
  as the smallest fruit the FP32 model finds in the calibration frames keeps that many pixels across in the network
  input. Only a few constants of a YOLOv8/11 head depend on the input size (the anchor grid, its strides and two
  reshape shapes of the DFL); they are recomputed and checked against the originals before anything is written.

``onnx`` (the ONNX protobuf library, which ``onnxruntime.quantization`` needs) is imported here only: install it with
``pip install onnx`` (the ``quantize`` extra) to use this command.
"""

from __future__ import annotations

import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterable

import numpy as np

from ...errors import ConfigError, ModelError, OutputError

if TYPE_CHECKING:
    from ...config import QuantizeConfig

log = logging.getLogger(__name__)

STRIDES = (8, 16, 32)  # the three detection scales of a YOLOv8/11 head


def _import_onnx():
    try:
        import onnx
        from onnxruntime import quantization  # noqa: F401  (needs onnx too)
    except ImportError:
        raise ConfigError("fruittrack quantize needs the 'onnx' package: pip install onnx "
                          "(or pip install 'fruittrack[quantize]')") from None
    return onnx


# --------------------------------------------------------------------------------------------- input size


def anchor_grid(h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Ultralytics' ``make_anchors`` for an ``h x w`` input: cell centres ``(1, 2, A)`` (x, y in cells) and the
    stride of each anchor ``(1, A)``, scales 8, 16, 32 in that order, rows outer."""
    points, strides = [], []
    for s in STRIDES:
        ys, xs = np.meshgrid(np.arange(h // s) + 0.5, np.arange(w // s) + 0.5, indexing="ij")
        points.append(np.stack([xs.ravel(), ys.ravel()]))
        strides.append(np.full(xs.size, float(s)))
    return np.concatenate(points, 1)[None].astype(np.float32), np.concatenate(strides)[None].astype(np.float32)


def resize_input(model, h: int, w: int, path: Path) -> None:
    """Rewrite ``model`` (an onnx ModelProto with a static square-or-not input) in place to an ``h x w`` input.

    Every initializer that depends on the anchor count is recognised by value (the anchor grid, the strides, the
    DFL reshape shapes) and replaced; anything else with the anchor count in it means a head this function does
    not know, and nothing is changed."""
    from onnx import numpy_helper

    inp = model.graph.input[0]
    dims = inp.type.tensor_type.shape.dim
    h0, w0 = int(dims[2].dim_value), int(dims[3].dim_value)
    if h0 <= 0 or w0 <= 0:
        raise ModelError(f"{path}: the input size is dynamic; resizing needs a static export")
    if h % STRIDES[-1] or w % STRIDES[-1]:
        raise ConfigError(f"input size {h}x{w} must be a multiple of {STRIDES[-1]}")
    a0 = anchor_grid(h0, w0)
    a1 = anchor_grid(h, w)
    n0, n1 = a0[1].shape[1], a1[1].shape[1]
    replaced = {"anchors": 0, "strides": 0, "shapes": 0}
    for init in model.graph.initializer:
        arr = numpy_helper.to_array(init)
        new = None
        if arr.shape == a0[0].shape and np.array_equal(arr, a0[0]):
            new, key = a1[0], "anchors"
        elif arr.shape == a0[1].shape and np.array_equal(arr, a0[1]):
            new, key = a1[1], "strides"
        elif arr.dtype == np.int64 and arr.ndim == 1 and n0 in arr.tolist():
            new, key = np.where(arr == n0, n1, arr).astype(np.int64), "shapes"
        elif n0 in arr.shape:
            raise ModelError(f"{path}: initializer {init.name} {list(arr.shape)} depends on the input size in a way "
                             "fruittrack does not recognise; cannot resize this model's input")
        if new is not None:
            init.CopyFrom(numpy_helper.from_array(new.astype(arr.dtype), init.name))
            replaced[key] += 1
    if not replaced["anchors"] or not replaced["strides"]:
        raise ModelError(f"{path}: no YOLOv8/11 anchor grid for a {h0}x{w0} input found; cannot resize its input")
    dims[2].dim_value, dims[3].dim_value = h, w
    for out in model.graph.output:  # output shapes are re-inferred by onnxruntime; drop the stale static ones
        for d in out.type.tensor_type.shape.dim:
            d.dim_param, d.dim_value = "", 0
            d.ClearField("dim_value")
            d.ClearField("dim_param")
    del model.graph.value_info[:]
    meta = {p.key: p for p in model.metadata_props}
    if "imgsz" in meta:
        meta["imgsz"].value = f"[{h}, {w}]"
    log.info("%s: input %dx%d -> %dx%d (%d -> %d anchors)", path, h0, w0, h, w, n0, n1)


def input_size_for(frame_hw: tuple[int, int], model_hw: tuple[int, int], fit_to_frames: bool,
                   smallest_fruit_px: float | None, min_fruit_px: float, stride: int = STRIDES[-1]) -> tuple[int, int]:
    """The network input (h, w): the model's own; or the frames' aspect at the model's letterbox scale
    (``fit_to_frames``); either scaled down as far as the smallest fruit (``smallest_fruit_px`` across in the image)
    keeps ``min_fruit_px`` pixels across in the input (``min_fruit_px`` 0: never scaled down, never up).
    Sides are rounded up to multiples of ``stride``."""
    fh, fw = frame_hw
    mh, mw = model_hw
    r0 = min(mh / fh, mw / fw)  # the letterbox's scale
    r = min(r0, min_fruit_px / smallest_fruit_px) if min_fruit_px > 0 and smallest_fruit_px else r0

    def up(x: float) -> int:
        return max(stride, int(np.ceil(x / stride - 1e-9)) * stride)

    if fit_to_frames:
        return up(fh * r), up(fw * r)
    return (mh, mw) if r == r0 else (up(mh * r / r0), up(mw * r / r0))


# --------------------------------------------------------------------------------------------- INT8


@dataclass
class QuantizeReport:
    """What :func:`quantize_model` wrote: input size, calibration frames used, smallest fruit seen (pixels)."""

    out: Path
    method: str
    input_hw: tuple[int, int]
    calibration_frames: int
    smallest_fruit_px: float | None


def _conv_structure(model):
    """The graph's nodes (topological order), whether each is a real (learnt) convolution, whether some path from
    its outputs passes a real convolution, and whether some path to its inputs does."""
    from onnx import numpy_helper

    inits = {i.name: i for i in model.graph.initializer}

    def real_conv(node) -> bool:
        if node.op_type not in ("Conv", "ConvTranspose"):
            return False
        w = inits.get(node.input[1]) if len(node.input) > 1 else None
        if w is None:
            return True
        a = numpy_helper.to_array(w)  # the DFL's 1x1 convolution holds the bin indices 0..15: a fixed expectation
        return not (a.shape[0] == 1 and np.array_equal(a.ravel(), np.arange(a.size)))

    nodes = list(model.graph.node)
    conv = [real_conv(n) for n in nodes]
    consumers: dict[str, list[int]] = {}
    producer: dict[str, int] = {}
    for k, node in enumerate(nodes):
        for name in node.input:
            consumers.setdefault(name, []).append(k)
        for name in node.output:
            producer[name] = k
    # ONNX lists the nodes in topological order: every consumer of a node comes after it, every producer before.
    reaches_conv = [False] * len(nodes)
    for k in reversed(range(len(nodes))):
        reaches_conv[k] = any(conv[c] or reaches_conv[c] for out in nodes[k].output for c in consumers.get(out, []))
    after_conv = [False] * len(nodes)
    for k in range(len(nodes)):
        after_conv[k] = any(conv[p] or after_conv[p] for p in (producer.get(i) for i in nodes[k].input)
                            if p is not None)
    return nodes, conv, reaches_conv, after_conv, producer


def decode_tail(model) -> list[str]:
    """Names of the nodes that stay FP32: those after the last real convolution on every path to an output.

    A YOLO head concatenates box coordinates in input pixels (0..640) with class probabilities (0..1) into output0;
    one INT8 scale for both rounds every score to 0 (measured: no detection left). The decode after the
    convolutions (reshapes, concatenations, the DFL's softmax and fixed expectation convolution, the sigmoid, the
    anchor arithmetic) is a small share of the time, so it runs in FP32 and the convolutions in INT8."""
    nodes, conv, reaches_conv, _, _ = _conv_structure(model)
    return [n.name for n, c, r in zip(nodes, conv, reaches_conv) if not c and not r]


def first_last_convs(model) -> list[str]:
    """Names of the convolutions at both ends of the network, kept FP32 by ``QuantizeConfig.fp32_first_last``:

    * the first real convolution on every path from the input (it reads the image, whose quantised values fill the
      whole 0..255 range), with its activation (the nodes after it, up to the next convolution, that read nothing
      but its outputs: a SiLU's Sigmoid and Mul);
    * the last real convolution on every path to an output: the raw class logits that the score threshold reads,
      the box distributions, the mask coefficients and the prototypes.

    Why: on x86 without VNNI (AVX2 only), onnxruntime's u8 x s8 convolution adds pairs of products in int16
    (``vpmaddubsw``), which saturates where large activations meet large weights. On the apple YOLOv8n-seg
    (docs/STATUS.md, session 11) quantising one block at a time, these two ends are where the class score moves
    most, each sinking its logit by 0.05-0.09 on average (the other 21 blocks: 0.031 at most, either way). Run
    without the integer kernels (onnxruntime's graph optimisation off: dequantise, FP32 convolution, quantise),
    the same QDQ model moves it by under 0.01 at these two ends and the same as with them everywhere else: the
    kernel's saturation, not the INT8 grid (benchmarks/int8_sensitivity.py). All INT8, the scores sink by
    0.02-0.05 and the detections scored just above the threshold are lost. The two ends hold 2.5 % of the
    model's multiply-adds (at 640x640; measured 1-2 % slower than all-INT8)."""
    nodes, conv, reaches_conv, after_conv, producer = _conv_structure(model)
    inits = {i.name for i in model.graph.initializer}
    first = {k for k in range(len(nodes)) if conv[k] and not after_conv[k]}
    group, outs = set(first), {o for k in first for o in nodes[k].output}
    for k, node in enumerate(nodes):  # the first convolutions' activations
        if conv[k] or k in group:
            continue
        srcs = [i for i in node.input if i and i not in inits and producer.get(i) is not None
                and nodes[producer[i]].op_type != "Constant"]
        if srcs and all(i in outs for i in srcs):
            group.add(k)
            outs.update(node.output)
    last = {k for k in range(len(nodes)) if conv[k] and not reaches_conv[k]}
    return [nodes[k].name for k in sorted(group | last)]


class _Calibration:
    """``onnxruntime.quantization.CalibrationDataReader`` over preprocessed input tensors."""

    def __init__(self, name: str, tensors: list[np.ndarray]):
        self._name, self._it = name, iter(tensors)

    def get_next(self):
        t = next(self._it, None)
        return None if t is None else {self._name: t}


def smallest_fruit_px(sizes_px: Iterable[float], quantile: float = 0.05) -> float | None:
    """The small end (``quantile``) of the fruits' sizes across (pixels): a robust 'smallest fruit'."""
    sizes = np.asarray(list(sizes_px), float)
    return float(np.quantile(sizes, quantile)) if len(sizes) else None


def _write_atomic(out: Path, write) -> None:
    """``write(tmp_path)`` then rename to ``out``: an interrupted run leaves no half-written model."""
    out = Path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.tmp-", suffix=".onnx", dir=out.parent)
        os.close(fd)
    except OSError as e:
        raise OutputError(f"{out}: cannot write the model ({e.strerror})") from None
    try:
        write(Path(tmp))
        os.replace(tmp, out)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def quantize_model(model_path: Path, out: Path, calib_rgb: Iterable[np.ndarray], cfg: "QuantizeConfig",
                   onnx_cfg) -> QuantizeReport:
    """Write an INT8 (method ``static`` or ``dynamic``; ``none``: FP32) and, when ``cfg`` asks, resized copy of ``model_path`` to ``out``.

    ``calib_rgb``: RGB frames (H,W,3) of the user's sequence; the FP32 model (``onnx_cfg``'s thresholds) measures
    the fruit sizes on them, and static quantisation calibrates its activation ranges on them, letterboxed to the
    written model's input size."""
    onnx = _import_onnx()
    from onnxruntime.quantization import (CalibrationMethod, QuantFormat, QuantType, quantize_dynamic,
                                          quantize_static)
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from .segmenter import YoloOnnxSegmenter

    fp32 = YoloOnnxSegmenter(model_path, onnx_cfg)
    frames = list(calib_rgb)
    if not frames:
        raise ConfigError(f"{model_path}: no calibration frames given; expected at least one RGB frame")
    sizes = []
    for rgb in frames:
        det = fp32(rgb)
        b = det.boxes_xyxy
        sizes.extend(np.minimum(b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]).tolist())
    small = smallest_fruit_px(sizes)
    h, w = input_size_for(frames[0].shape[:2], (fp32.in_h, fp32.in_w), cfg.fit_input_to_frames, small,
                          cfg.min_fruit_px)
    with tempfile.TemporaryDirectory(prefix="fruittrack-quantize-") as tmp:
        src = Path(tmp) / "fp32.onnx"
        model = onnx.load(str(model_path))
        if (h, w) != (fp32.in_h, fp32.in_w):
            resize_input(model, h, w, model_path)
        onnx.save(model, str(src))
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        if cfg.method == "none":
            def write(tmp_out: Path) -> None:
                onnx.save(model, str(tmp_out))
        elif cfg.method == "dynamic":
            def write(tmp_out: Path) -> None:
                quantize_dynamic(str(pre), str(tmp_out), weight_type=QuantType.QUInt8)
        else:
            resized = YoloOnnxSegmenter(src, onnx_cfg)
            tensors = [resized.preprocess(rgb)[0] for rgb in frames]
            method = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
                      "percentile": CalibrationMethod.Percentile}[cfg.calibration]

            pre_model = onnx.load(str(pre))
            exclude = decode_tail(pre_model) + (first_last_convs(pre_model) if cfg.fp32_first_last else [])

            def write(tmp_out: Path) -> None:
                quantize_static(str(pre), str(tmp_out), _Calibration(resized.input_name, tensors),
                                quant_format=QuantFormat.QDQ, per_channel=cfg.per_channel,
                                nodes_to_exclude=exclude,
                                activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                                calibrate_method=method)
        _write_atomic(out, write)
    return QuantizeReport(Path(out), cfg.method, (h, w), len(frames), small)


def calibration_indices(n: int, k: int) -> np.ndarray:
    """``k`` frame indices spread evenly over ``n`` frames (all of them when ``n <= k``)."""
    return np.unique(np.linspace(0, n - 1, min(n, k)).round().astype(int)) if n else np.zeros(0, int)


def quantize_sequence(model_path: Path, calib_dir: Path, out: Path, cfg) -> QuantizeReport:
    """:func:`quantize_model` with ``cfg.quantize.calibration_frames`` frames of the recording ``calib_dir`` (any
    format ``fruittrack map`` reads) and the thresholds of ``cfg.segmentation.onnx``."""
    from ...dataloaders import open_from_config
    from ...errors import InputError

    seq = open_from_config(Path(calib_dir), cfg)
    if len(seq) == 0:
        raise InputError(calib_dir, "no frames; expected a recording with frames to calibrate on")
    idx = calibration_indices(len(seq), cfg.quantize.calibration_frames)
    return quantize_model(Path(model_path), Path(out), (seq.read_rgb(int(i)) for i in idx), cfg.quantize,
                          cfg.segmentation.onnx)
