"""What an exported ONNX model says about itself: the onnxruntime session, its Ultralytics metadata (task, stride,
names, imgsz, end2end), its image input and its output layout (see the package docstring's table)."""

from __future__ import annotations

import ast
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...errors import InputError, ModelError

log = logging.getLogger(__name__)

_BAD_TASKS = {"classify": "image classification", "pose": "pose estimation", "obb": "oriented-box detection",
              "semantic": "semantic segmentation"}


# --------------------------------------------------------------------------------------------- session, metadata


def open_session(path: Path, threads: int):
    """An onnxruntime CPU session of the model file ``path`` with ``threads`` intra-op threads (0: all cores)."""
    if not path.is_file():
        raise InputError(path, "missing; expected an ONNX model file (export one with "
                               "`yolo export model=best.pt format=onnx`, see docs/onnx.md)")
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = max(threads, 0)
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    # Worker threads sleep instead of spin-waiting between runs: the rest of the pipeline (and the prefetch
    # thread) share the same few cores.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own pybind exception types
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise InputError(path, f"not a loadable ONNX model ({first[:300]})") from None


def check_task(meta: dict, path: Path) -> None:
    """Refuse models whose metadata names a task other than segmentation or detection."""
    task = meta.get("task")
    if task in _BAD_TASKS:
        raise ModelError(f"{path}: a {_BAD_TASKS[task]} model (metadata task={task!r}); "
                         "expected a YOLO instance segmentation (task=segment) or detection (task=detect) model")


def parse_stride(raw: str | None) -> int:
    try:
        return int(raw if raw is not None else 32)
    except ValueError:
        return 32


_NOT_A_LITERAL = object()


def _literal(raw: str | None):
    """The Python literal of a metadata string (None when absent, ``_NOT_A_LITERAL`` when it is not one)."""
    if raw is None:
        return None
    try:
        return ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        return _NOT_A_LITERAL


def parse_names(raw: str | None) -> dict[int, str] | None:
    if raw is None:
        return None
    value = _literal(raw)
    if value is _NOT_A_LITERAL:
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


def parse_imgsz(raw: str | None) -> tuple[int, int] | None:
    value = _literal(raw)
    if isinstance(value, int):
        return value, value
    if isinstance(value, (list, tuple)) and len(value) in (1, 2) and all(isinstance(v, int) for v in value):
        return (value[0], value[0]) if len(value) == 1 else (value[0], value[1])
    return None


def literal_bool(raw: str | None) -> bool | None:
    value = _literal(raw)
    return value if isinstance(value, bool) else None


def static_dim(dim) -> int | None:
    """A graph dimension as an int, or None when it is symbolic (dynamic)."""
    return dim if isinstance(dim, int) and dim > 0 else None


# --------------------------------------------------------------------------------------------- input, outputs


@dataclass(frozen=True)
class InputSpec:
    name: str
    dtype: type  # np.float32 or np.float16
    dynamic: bool  # height or width symbolic: letterboxed to the metadata imgsz with the minimal pad
    h: int
    w: int


def input_spec(session, imgsz: tuple[int, int] | None, stride: int, path: Path) -> InputSpec:
    """The one image input ``[1,3,H,W]``: its name, element type and size (the metadata's imgsz when dynamic)."""
    inputs = session.get_inputs()
    if len(inputs) != 1:
        raise ModelError(f"{path}: expected one image input, the model has {len(inputs)}")
    inp = inputs[0]
    shape = list(inp.shape)
    if len(shape) != 4 or (static_dim(shape[1]) not in (None, 3)):
        raise ModelError(f"{path}: expected an image input [1,3,H,W], got {inp.name} {shape}")
    if static_dim(shape[0]) not in (None, 1):
        raise ModelError(f"{path}: input batch size is {shape[0]}; export with batch=1")
    if inp.type == "tensor(float16)":
        dtype = np.float16
    elif inp.type == "tensor(float)":
        dtype = np.float32
    else:
        raise ModelError(f"{path}: input type {inp.type} is not supported; expected float32 or float16")
    h, w = static_dim(shape[2]), static_dim(shape[3])
    dynamic = h is None or w is None
    if dynamic:
        if imgsz is None:
            raise ModelError(f"{path}: input size is dynamic ({shape}) and the metadata has no imgsz; "
                             "export with a fixed imgsz (dynamic=False)")
        h, w = imgsz
    elif imgsz is not None and tuple(imgsz) != (h, w):
        log.warning("%s: metadata imgsz %s differs from the input shape %dx%d; using the input shape",
                    path, imgsz, h, w)
    if h < stride or w < stride or h % stride or w % stride:
        raise ModelError(f"{path}: input size {h}x{w} is not a positive multiple of the model stride {stride}")
    return InputSpec(inp.name, dtype, dynamic, int(h), int(w))


@dataclass(frozen=True)
class OutputSpec:
    names: list[str]
    pred_idx: int  # output0: the candidates
    proto_idx: int | None  # output1: the mask prototypes (None: a detection model)
    nm: int  # mask coefficients per candidate (0 without prototypes)
    pred_shape: tuple  # output0's graph shape (dimensions may be symbolic)


def output_spec(session, path: Path) -> OutputSpec:
    """output0 ``[1,C,A]`` and, for segmentation, the prototypes ``[1,nm,H/4,W/4]``."""
    outs = session.get_outputs()
    names = [o.name for o in outs]
    ranks = [len(o.shape) for o in outs]
    if len(outs) == 2 and sorted(ranks) == [3, 4]:
        pred_idx, proto_idx = ranks.index(3), ranks.index(4)
        nm = static_dim(outs[proto_idx].shape[1])
        if nm is None:
            raise ModelError(f"{path}: the mask prototype output has a dynamic channel count")
    elif len(outs) == 1 and ranks == [3]:
        pred_idx, proto_idx, nm = 0, None, 0
    else:
        desc = ", ".join(f"{o.name} {list(o.shape)}" for o in outs)
        raise ModelError(f"{path}: not a YOLO segmentation or detection model: expected output0 [1,C,A] (+ mask "
                         f"prototypes [1,32,H/4,W/4] for segmentation), got {desc}")
    pshape = tuple(outs[pred_idx].shape)
    if static_dim(pshape[0]) not in (None, 1):
        raise ModelError(f"{path}: output batch size is {pshape[0]}; export with batch=1")
    return OutputSpec(names, pred_idx, proto_idx, nm, pshape)


def _anchor_count(h: int, w: int) -> int:
    return sum((h // s) * (w // s) for s in (8, 16, 32))


def resolve_layout(d1: int, d2: int, nm: int, names: dict[int, str] | None, end2end: bool | None,
                   in_hw: tuple[int, int], path: Path) -> tuple[str, int]:
    """('v8' | 'v5' | 'e2e', number of classes) from output0 [1, d1, d2], ``nm`` mask coefficients, the metadata's
    class names and end2end flag, for the input size ``in_hw``."""
    nc = len(names) if names else None
    h, w = in_hw
    v5_anchors = 3 * _anchor_count(h, w)
    names_txt = f"{nc} class name(s) in the metadata" if nc else "no class names in the metadata"
    expected = (f"[1,4+nc+{nm},A] (YOLOv8/11/26), [1,A,5+nc+{nm}] (YOLOv5) or [1,K,6+{nm}] (end-to-end), "
                f"with {names_txt}")
    if end2end:
        if d2 == 6 + nm:
            return "e2e", nc or 0
        raise ModelError(f"{path}: metadata says end2end but output0 is [1,{d1},{d2}]; expected [1,K,{6 + nm}]")
    if nc:
        if d1 == 4 + nc + nm:
            return "v8", nc
        if d2 == 5 + nc + nm and (d1 == v5_anchors or d2 != 6 + nm):
            return "v5", nc
        if d2 == 6 + nm and end2end is not False:
            return "e2e", nc
        if d2 == 5 + nc + nm:
            return "v5", nc
        raise ModelError(f"{path}: output0 [1,{d1},{d2}] does not fit a YOLO "
                         f"{'segmentation' if nm else 'detection'} head: expected {expected}")
    # No names: infer the class count from the shape.
    if d2 == 6 + nm and d1 != v5_anchors and end2end is not False:
        return "e2e", 0
    if d1 < d2 and d1 - 4 - nm >= 1:
        return "v8", d1 - 4 - nm
    if d1 > d2 and d2 - 5 - nm >= 1:
        return "v5", d2 - 5 - nm
    raise ModelError(f"{path}: output0 [1,{d1},{d2}] does not fit a YOLO head: expected {expected}")
