"""The ``onnx`` segmenter: decoding on tiny hand-built ONNX graphs with known outputs, and on the real apple model."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from onnx import TensorProto, helper, numpy_helper  # noqa: E402
from conftest import DATA, MODELS, needs_shared  # noqa: E402

from fruittrack.config import OnnxConfig, SegmentationConfig  # noqa: E402
from fruittrack.errors import ConfigError, InputError, ModelError  # noqa: E402
from fruittrack.io import Frame  # noqa: E402
from fruittrack.segmentation import make_segmenter  # noqa: E402
from fruittrack.segmentation.onnx_yolo import (  # noqa: E402
    YoloOnnxSegmenter as _YoloOnnxSegmenter, batched_nms, letterbox_params, nms)


def YoloOnnxSegmenter(model_path, **settings):
    """The segmenter of ``OnnxConfig(**settings)`` (the schema's defaults for the rest) on ``model_path``."""
    if "classes" in settings:
        settings["classes"] = list(settings["classes"])
    return _YoloOnnxSegmenter(model_path, OnnxConfig(**settings))

MODEL = MODELS / "apple_yolov8n_seg.onnx"
REFERENCE = MODELS / "apple_yolov8n_seg.reference_predictions.json"
ORCHARD = DATA / "grap_orchard"
needs_model_and_data = needs_shared(MODEL, REFERENCE, ORCHARD)


# --------------------------------------------------------------------------------------------- tiny graphs


def make_model(path: Path, outputs: dict, input_shape=(1, 3, 640, 640), input_type=TensorProto.FLOAT,
               metadata: dict | None = None, output_shapes: dict | None = None) -> Path:
    """An ONNX graph that ignores its image (beyond an input-dependent zero) and returns fixed tensors."""
    nodes, inits = [], [numpy_helper.from_array(np.array(0.0, np.float32), "zero")]
    src = "images"
    if input_type == TensorProto.FLOAT16:
        nodes.append(helper.make_node("Cast", ["images"], ["images_f"], to=TensorProto.FLOAT))
        src = "images_f"
    nodes += [helper.make_node("ReduceMean", [src], ["m"], keepdims=0),
              helper.make_node("Mul", ["m", "zero"], ["z"])]
    outs = []
    for name, arr in outputs.items():
        arr = np.asarray(arr, np.float32)
        inits.append(numpy_helper.from_array(arr, f"{name}_const"))
        nodes.append(helper.make_node("Add", [f"{name}_const", "z"], [name]))
        shape = (output_shapes or {}).get(name, list(arr.shape))
        outs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, shape))
    graph = helper.make_graph(nodes, "fixed", [helper.make_tensor_value_info("images", input_type, list(input_shape))],
                              outs, initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for k, v in (metadata if metadata is not None else {"names": {0: "apple"}, "stride": 32}).items():
        p = model.metadata_props.add()
        p.key, p.value = k, str(v)
    onnx.save(model, str(path))
    return path


def v8_pred(dets, nc=1, nm=1, anchors=16):
    """[1, 4+nc+nm, A]: dets = [(cx, cy, w, h, class, score, coeffs)] in input pixels; other anchors score 0."""
    p = np.zeros((4 + nc + nm, anchors), np.float32)
    p[:4] = np.array([[320, 320, 10, 10]], np.float32).T
    for a, (cx, cy, w, h, c, s, coef) in enumerate(dets):
        p[:4, a] = (cx, cy, w, h)
        p[4 + c, a] = s
        p[4 + nc:, a] = coef
    return p[None]


def v5_pred(dets, nc=1, nm=1, anchors=40):
    """[1, A, 5+nc+nm]: dets = [(cx, cy, w, h, obj, class_probs, coeffs)]."""
    p = np.zeros((anchors, 5 + nc + nm), np.float32)
    p[:, :4] = (320, 320, 10, 10)
    for a, (cx, cy, w, h, obj, probs, coef) in enumerate(dets):
        p[a, :5] = (cx, cy, w, h, obj)
        p[a, 5:5 + nc] = probs
        p[a, 5 + nc:] = coef
    return p[None]


def ones_protos(nm=1, size=160):
    return np.ones((1, nm, size, size), np.float32)


def orig_to_input_box(box, lb):
    x1, y1, x2, y2 = box
    return (x1 * lb.gain_x + lb.left, y1 * lb.gain_y + lb.top, x2 * lb.gain_x + lb.left, y2 * lb.gain_y + lb.top)


def frame(h, w, fill=100):
    return Frame(0, "000000", np.full((h, w, 3), fill, np.uint8), np.zeros((h, w), np.float32))


# --------------------------------------------------------------------------------------------- letterbox


@pytest.mark.parametrize("h0,w0,exp", [
    (1080, 1920, (360, 640, 140, 0)),   # landscape 16:9
    (480, 640, (480, 640, 80, 0)),      # VGA: no resize
    (1920, 1080, (640, 360, 0, 140)),   # portrait
    (481, 640, (481, 640, 79, 0)),      # odd pad: the extra row goes to the bottom
    (333, 777, (274, 640, 183, 0)),
    (100, 100, (640, 640, 0, 0)),       # up-scaling
])
def test_letterbox_geometry(h0, w0, exp):
    lb = letterbox_params(h0, w0, 640, 640)
    assert (lb.new_h, lb.new_w, lb.top, lb.left) == exp
    assert (lb.in_h, lb.in_w) == (640, 640)


def test_letterbox_auto_pads_to_stride_multiple():
    lb = letterbox_params(1080, 1920, 640, 640, auto=True, stride=32)
    assert (lb.in_h, lb.in_w, lb.new_h, lb.top) == (384, 640, 360, 12)


def test_preprocess_tensor_is_rgb_over_255_with_grey_pad(tmp_path):
    import cv2

    seg = YoloOnnxSegmenter(make_model(tmp_path / "m.onnx", {"output0": v8_pred([]), "output1": ones_protos()}))
    rgb = np.zeros((480, 640, 3), np.uint8)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 200, 50, 10
    t, lb = seg.preprocess(rgb)
    assert t.shape == (1, 3, 640, 640) and t.dtype == np.float32
    assert np.allclose(t[0, :, 0, 0], 114 / 255)  # pad
    assert np.allclose(t[0, :, 320, 320], np.array([200, 50, 10]) / 255)  # channel 0 is red
    # non-square original: byte-identical to resize + copyMakeBorder with Ultralytics' rounding
    rgb = np.random.default_rng(0).integers(0, 255, (1080, 1920, 3), dtype=np.uint8)
    t, lb = seg.preprocess(rgb)
    ref = cv2.copyMakeBorder(cv2.resize(rgb, (640, 360), interpolation=cv2.INTER_LINEAR), 140, 140, 0, 0,
                             cv2.BORDER_CONSTANT, value=(114, 114, 114))
    assert np.array_equal(np.round(t[0].transpose(1, 2, 0) * 255).astype(np.uint8), ref)


def test_float16_input_model(tmp_path):
    box = (300, 300, 40, 40, 0, 0.9, [1.0])
    path = make_model(tmp_path / "h.onnx", {"output0": v8_pred([box]), "output1": ones_protos()},
                      input_type=TensorProto.FLOAT16)
    seg = YoloOnnxSegmenter(path)
    t, _ = seg.preprocess(np.zeros((640, 640, 3), np.uint8))
    assert t.dtype == np.float16
    assert len(seg(frame(640, 640))) == 1


# --------------------------------------------------------------------------------------------- NMS


def _nms_bruteforce(boxes, scores, thr):
    order = sorted(range(len(scores)), key=lambda i: -scores[i])
    keep = []
    for i in order:
        ok = True
        for j in keep:
            a, b = boxes[i], boxes[j]
            iw = max(0, min(a[2], b[2]) - max(a[0], b[0]))
            ih = max(0, min(a[3], b[3]) - max(a[1], b[1]))
            inter = iw * ih
            u = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
            if u > 0 and inter / u > thr:
                ok = False
                break
        if ok:
            keep.append(i)
    return keep


def test_nms_matches_bruteforce_greedy():
    rng = np.random.default_rng(1)
    xy = rng.uniform(0, 200, (300, 2))
    wh = rng.uniform(5, 60, (300, 2))
    boxes = np.concatenate([xy, xy + wh], 1)
    scores = rng.uniform(0, 1, 300)
    for thr in (0.3, 0.5, 0.7):
        assert nms(boxes, scores, thr).tolist() == _nms_bruteforce(boxes, scores, thr)


def test_nms_suppresses_only_strictly_above_threshold_and_per_class():
    boxes = np.array([[0, 0, 10, 10], [0, 0, 10, 5], [0, 0, 10, 10]], float)  # IoU(0,1) = 0.5
    scores = np.array([0.9, 0.8, 0.7])
    assert nms(boxes[:2], scores[:2], 0.5).tolist() == [0, 1]  # IoU == threshold: kept (torchvision: > thr)
    assert nms(boxes[:2], scores[:2], 0.49).tolist() == [0]
    assert batched_nms(boxes, scores, np.array([0, 0, 1]), 0.7).tolist() == [0, 1, 2]  # other class survives
    assert batched_nms(boxes, scores, np.array([0, 0, 0]), 0.7).tolist() == [0, 1]


def test_overlapping_boxes_decoded_through_nms(tmp_path):
    dets = [(300, 300, 60, 60, 0, 0.9, [1.0]), (302, 301, 60, 60, 0, 0.8, [1.0]),  # duplicate: suppressed
            (302, 301, 60, 60, 1, 0.85, [1.0]),  # same place, other class: kept (class-aware)
            (500, 500, 40, 40, 0, 0.6, [1.0])]
    path = make_model(tmp_path / "m.onnx", {"output0": v8_pred(dets, nc=2), "output1": ones_protos()},
                      metadata={"names": {0: "apple", 1: "pear"}})
    det = YoloOnnxSegmenter(path, conf_threshold=0.25, iou_threshold=0.7)(frame(640, 640))
    assert np.allclose(det.scores, [0.9, 0.85, 0.6])
    assert det.classes.tolist() == [0, 1, 0]
    assert det.class_names == {0: "apple", 1: "pear"}
    assert det.masks.dtype == bool and det.masks.shape == (3, 640, 640)
    assert det.boxes_xyxy.dtype == np.float32 and det.scores.dtype == np.float32 and det.classes.dtype == np.int32
    det = YoloOnnxSegmenter(path, conf_threshold=0.25, max_det=2)(frame(640, 640))
    assert np.allclose(det.scores, [0.9, 0.85])


# --------------------------------------------------------------------------------------------- decoding


def test_no_detection(tmp_path):
    path = make_model(tmp_path / "m.onnx", {"output0": v8_pred([(300, 300, 50, 50, 0, 0.2, [1.0])]),
                                            "output1": ones_protos()})
    det = YoloOnnxSegmenter(path, conf_threshold=0.25)(frame(480, 640))
    assert len(det) == 0 and det.masks.shape == (0, 480, 640) and det.boxes_xyxy.shape == (0, 4)
    assert det.class_names == {0: "apple"}


@pytest.mark.parametrize("mode", ["polygon", "input", "native"])
@pytest.mark.parametrize("h0,w0", [(1080, 1920), (480, 640), (1920, 1080), (333, 777)])
def test_boxes_and_masks_back_in_original_pixels(tmp_path, h0, w0, mode):
    """A box placed at known original pixels comes back there; with all-positive prototypes its mask is the box."""
    lb = letterbox_params(h0, w0, 640, 640)
    box_o = (0.3 * w0, 0.4 * h0, 0.5 * w0, 0.7 * h0)
    x1, y1, x2, y2 = orig_to_input_box(box_o, lb)
    dets = [((x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1, 0, 0.9, [1.0])]
    path = make_model(tmp_path / "m.onnx", {"output0": v8_pred(dets), "output1": ones_protos()})
    det = YoloOnnxSegmenter(path, mask_mode=mode)(frame(h0, w0))
    assert len(det) == 1
    assert np.allclose(det.boxes_xyxy[0], box_o, atol=0.05)
    m = det.masks[0]
    assert m.shape == (h0, w0)
    ys, xs = np.nonzero(m)
    px = max(1 / lb.gain_x, 1.0) + 1  # one input pixel, in original pixels
    assert abs(xs.min() - box_o[0]) <= px and abs(xs.max() + 1 - box_o[2]) <= px
    assert abs(ys.min() - box_o[1]) <= px and abs(ys.max() + 1 - box_o[3]) <= px
    area = (box_o[2] - box_o[0]) * (box_o[3] - box_o[1])
    assert abs(m.sum() / area - 1) < 0.05
    assert m[ys.min():ys.max() + 1, xs.min():xs.max() + 1].all()  # a filled rectangle


def test_mask_shape_follows_prototypes(tmp_path):
    """Prototype = a disc of radius 20 proto pixels (80 input pixels); coefficient sign selects inside/outside."""
    yy, xx = np.mgrid[0:160, 0:160]
    disc = (20.0 ** 2 - ((yy + 0.5 - 80) ** 2 + (xx + 0.5 - 80) ** 2)).astype(np.float32)
    protos = np.stack([disc, np.ones_like(disc)])[None]
    dets = [(320, 320, 200, 200, 0, 0.9, [1.0, 0.0]),   # the disc, box larger than the disc
            (320, 320, 100, 200, 0, 0.8, [1.0, 0.0])]   # the same disc cut by a narrower box (IoU 0.5, kept)
    path = make_model(tmp_path / "m.onnx", {"output0": v8_pred(dets, nm=2), "output1": protos})
    for mode in ("polygon", "input", "native"):
        det = YoloOnnxSegmenter(path, mask_mode=mode)(frame(640, 640))
        assert len(det) == 2
        disc_area = np.pi * 80 ** 2
        assert abs(det.masks[0].sum() / disc_area - 1) < 0.03, mode
        xs = np.nonzero(det.masks[1].any(axis=0))[0]
        assert xs.min() >= 270 - 1 and xs.max() <= 370, mode  # cropped to its box (x 270..370)


def test_masks_at_the_image_border(tmp_path):
    """A box reaching over the image border (into the letterbox pad and beyond the input) is clipped; its mask
    stays inside the image and is not empty."""
    lb = letterbox_params(480, 640, 640, 640)  # top pad 80
    dets = [(20, 100, 80, 80, 0, 0.9, [1.0]),     # x from -20, y from 60 (inside the pad)
            (630, 555, 40, 30, 0, 0.8, [1.0]),    # x to 650 (beyond the input), y to 570 (pad from 560)
            (320, 40, 100, 60, 0, 0.7, [1.0])]    # entirely inside the top pad: empty mask, dropped
    path = make_model(tmp_path / "m.onnx", {"output0": v8_pred(dets), "output1": ones_protos()})
    for mode in ("polygon", "input", "native"):
        det = YoloOnnxSegmenter(path, mask_mode=mode)(frame(480, 640))
        assert len(det) == 2, mode
        assert np.allclose(det.boxes_xyxy[0], [0, 0, 60, 140 - lb.top], atol=1e-3)  # y from 60 - 80 < 0: clipped
        assert np.allclose(det.boxes_xyxy[1], [610, 540 - lb.top, 640, 480], atol=1e-3)
        for m, b in zip(det.masks, det.boxes_xyxy):
            ys, xs = np.nonzero(m)
            assert len(xs) and xs.min() >= 0 and xs.max() < 640 and ys.max() < 480
            assert xs.min() >= np.floor(b[0]) - 1 and xs.max() <= np.ceil(b[2]) and ys.max() <= np.ceil(b[3])
        assert det.masks[0][0, 0] and det.masks[1][479, 639]


def test_v5_layout_matches_v8_and_uses_objectness(tmp_path):
    v8 = [(200, 200, 50, 60, 0, 0.72, [1.0]), (400, 300, 30, 30, 1, 0.5, [1.0])]
    v5 = [(200, 200, 50, 60, 0.9, [0.8, 0.1], [1.0]),   # 0.9 * 0.8 = 0.72
          (400, 300, 30, 30, 0.625, [0.2, 0.8], [1.0]),  # 0.625 * 0.8 = 0.5
          (100, 500, 30, 30, 0.2, [1.0, 0.0], [1.0]),   # obj 0.2 < conf: not a candidate
          (500, 500, 30, 30, 0.3, [0.5, 0.5], [1.0])]   # obj passes, obj*cls = 0.15 < conf
    names = {"names": ["apple", "pear"], "stride": 32}  # YOLOv5 writes names as a list
    p8 = make_model(tmp_path / "v8.onnx", {"output0": v8_pred(v8, nc=2), "output1": ones_protos()},
                    metadata={"names": {0: "apple", 1: "pear"}})
    p5 = make_model(tmp_path / "v5.onnx", {"output0": v5_pred(v5, nc=2), "output1": ones_protos()}, metadata=names)
    d8 = YoloOnnxSegmenter(p8, conf_threshold=0.25)(frame(480, 640))
    s5 = YoloOnnxSegmenter(p5, conf_threshold=0.25)
    assert s5._layout == "v5"
    d5 = s5(frame(480, 640))
    assert len(d5) == 2
    assert np.allclose(d5.scores, d8.scores) and np.array_equal(d5.classes, d8.classes)
    assert np.allclose(d5.boxes_xyxy, d8.boxes_xyxy) and np.array_equal(d5.masks, d8.masks)
    assert d5.class_names == {0: "apple", 1: "pear"}


def test_v5_single_class_with_standard_anchor_count(tmp_path):
    """nc=1: 5+1+32 = 38 = 6+32 columns, like the end-to-end layout; the v5 anchor count (3 x 8400) decides."""
    p = np.zeros((1, 25200, 38), np.float32)
    p[0, 7, :6] = (320, 320, 64, 64, 0.9, 0.9)
    p[0, 7, 6:] = 0.1
    path = make_model(tmp_path / "v5.onnx", {"output0": p, "output1": ones_protos(32)},
                      metadata={"names": {0: "apple"}, "stride": 32})
    seg = YoloOnnxSegmenter(path, conf_threshold=0.25)
    assert seg._layout == "v5"
    det = seg(frame(640, 640))
    assert len(det) == 1 and np.isclose(det.scores[0], 0.81)


@pytest.mark.parametrize("meta", [{"names": {0: "apple", 1: "pear"}, "end2end": True},
                                  {"names": {0: "apple", 1: "pear"}}])
def test_end2end_layout(tmp_path, meta):
    rows = np.zeros((1, 300, 6 + 32), np.float32)
    rows[0, 0, :6] = (100, 100, 200, 180, 0.95, 1)
    rows[0, 1, :6] = (102, 101, 200, 180, 0.90, 1)  # overlaps row 0: end-to-end models get no NMS
    rows[0, 2, :6] = (300, 300, 400, 400, 0.20, 0)  # below conf
    rows[0, :3, 6:] = 0.5
    path = make_model(tmp_path / "e2e.onnx", {"output0": rows, "output1": ones_protos(32)}, metadata=meta)
    seg = YoloOnnxSegmenter(path, conf_threshold=0.25)
    assert seg._layout == "e2e"
    det = seg(frame(640, 640))
    assert np.allclose(det.scores, [0.95, 0.90]) and det.classes.tolist() == [1, 1]
    assert np.allclose(det.boxes_xyxy[0], [100, 100, 200, 180], atol=1e-4)
    det = YoloOnnxSegmenter(path, conf_threshold=0.25, classes=("apple",))(frame(640, 640))
    assert len(det) == 0


def test_detection_only_model_masks_are_boxes(tmp_path):
    p = np.zeros((1, 4 + 1, 10), np.float32)
    p[0, :5, 0] = (320, 320, 100, 50, 0.9)
    p[0, :5, 1] = (321, 320, 100, 50, 0.8)  # duplicate, suppressed
    path = make_model(tmp_path / "det.onnx", {"output0": p}, metadata={"names": {0: "apple"}, "task": "detect"})
    seg = YoloOnnxSegmenter(path)
    assert not seg.has_protos
    det = seg(frame(480, 640))  # top pad 80
    assert len(det) == 1
    assert np.allclose(det.boxes_xyxy[0], [270, 215, 370, 265])
    m = det.masks[0]
    assert m.sum() == 100 * 50 and m[215:265, 270:370].all()


def test_class_filter_by_name(tmp_path):
    dets = [(100, 100, 40, 40, 0, 0.9, [1.0]), (300, 300, 40, 40, 1, 0.9, [1.0]), (500, 500, 40, 40, 2, 0.9, [1.0])]
    meta = {"names": {0: "apple", 1: "leaf", 2: "pear"}}
    path = make_model(tmp_path / "m.onnx", {"output0": v8_pred(dets, nc=3), "output1": ones_protos()}, metadata=meta)
    det = YoloOnnxSegmenter(path, classes=("apple", "pear"))(frame(640, 640))
    assert sorted(det.classes.tolist()) == [0, 2]
    with pytest.raises(ModelError, match=r"'banana'.*'apple', 'leaf', 'pear'"):
        YoloOnnxSegmenter(path, classes=("banana",))


def test_names_fallbacks(tmp_path):
    pred = v8_pred([(100, 100, 40, 40, 1, 0.9, [1.0])], nc=2)
    path = make_model(tmp_path / "m.onnx", {"output0": pred, "output1": ones_protos()}, metadata={})
    seg = YoloOnnxSegmenter(path)
    assert seg.class_names == {0: "0", 1: "1"} and seg._layout == "v8"
    assert seg(frame(640, 640)).classes.tolist() == [1]


def test_dynamic_input_uses_imgsz_and_minimal_padding(tmp_path):
    # The decoder must see the input size actually fed: 1080x1920 -> 384x640 with imgsz 640 (auto letterbox).
    dets = [(320, 192, 64, 64, 0, 0.9, [1.0])]
    path = make_model(tmp_path / "dyn.onnx", {"output0": v8_pred(dets), "output1": ones_protos(1, 96)},
                      input_shape=(1, 3, "height", "width"),
                      output_shapes={"output0": [1, 6, "anchors"], "output1": [1, 1, "mh", "mw"]},
                      metadata={"names": {0: "apple"}, "imgsz": [640, 640], "stride": 32})
    seg = YoloOnnxSegmenter(path)
    assert seg.dynamic
    t, lb = seg.preprocess(np.zeros((1080, 1920, 3), np.uint8))
    assert t.shape == (1, 3, 384, 640) and lb.top == 12
    det = seg(frame(1080, 1920))
    assert np.allclose(det.boxes_xyxy[0], [(320 - 32) * 3, (192 - 32 - 12) * 3, (320 + 32) * 3, (192 + 32 - 12) * 3])


# --------------------------------------------------------------------------------------------- bad models


def test_model_file_missing_or_unreadable(tmp_path):
    with pytest.raises(InputError, match="missing"):
        YoloOnnxSegmenter(tmp_path / "nope.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"this is not a protobuf")
    with pytest.raises(InputError, match="bad.onnx.*not a loadable ONNX model"):
        YoloOnnxSegmenter(bad)
    with pytest.raises(ConfigError, match="model_path"):
        YoloOnnxSegmenter(None)


def test_not_a_segmentation_model(tmp_path):
    cls = make_model(tmp_path / "cls.onnx", {"output0": np.zeros((1, 1000))}, metadata={})
    with pytest.raises(ModelError, match="not a YOLO segmentation or detection model"):
        YoloOnnxSegmenter(cls)
    tagged = make_model(tmp_path / "cls2.onnx", {"output0": v8_pred([])}, metadata={"task": "classify"})
    with pytest.raises(ModelError, match="classification"):
        YoloOnnxSegmenter(tagged)
    pose = make_model(tmp_path / "pose.onnx", {"output0": np.zeros((1, 4 + 1 + 51, 8400))},
                      metadata={"names": {0: "person"}})  # keypoints: channel count does not fit the names
    with pytest.raises(ModelError, match=r"output0 \[1,56,8400\] does not fit"):
        YoloOnnxSegmenter(pose)
    mismatch = make_model(tmp_path / "mm.onnx", {"output0": v8_pred([], nc=1, nm=32), "output1": ones_protos(32)},
                          metadata={"names": {0: "a", 1: "b", 2: "c"}})
    with pytest.raises(ModelError, match="3 class name"):
        YoloOnnxSegmenter(mismatch)
    three = make_model(tmp_path / "three.onnx", {"output0": v8_pred([]), "output1": ones_protos(),
                                                 "output2": np.zeros((1, 2))})
    with pytest.raises(ModelError, match="not a YOLO"):
        YoloOnnxSegmenter(three)


def test_bad_input_size(tmp_path):
    out = {"output0": v8_pred([]), "output1": ones_protos()}
    with pytest.raises(ModelError, match="not a positive multiple of the model stride 32"):
        YoloOnnxSegmenter(make_model(tmp_path / "a.onnx", out, input_shape=(1, 3, 650, 650)))
    with pytest.raises(ModelError, match="dynamic.*no imgsz"):
        YoloOnnxSegmenter(make_model(tmp_path / "b.onnx", out, input_shape=(1, 3, "h", "w")))
    with pytest.raises(ModelError, match=r"expected an image input \[1,3,H,W\]"):
        YoloOnnxSegmenter(make_model(tmp_path / "c.onnx", out, input_shape=(1, 640, 640)))
    with pytest.raises(ModelError, match="batch"):
        YoloOnnxSegmenter(make_model(tmp_path / "d.onnx", out, input_shape=(4, 3, 640, 640)))


# --------------------------------------------------------------------------------------------- factory


def test_factory_builds_the_onnx_segmenter(tmp_path):
    path = make_model(tmp_path / "m.onnx", {"output0": v8_pred([]), "output1": ones_protos()})
    cfg = SegmentationConfig(method="onnx")
    cfg.onnx.model_path = str(path)
    cfg.onnx.conf_threshold = 0.3
    cfg.onnx.classes = ["apple"]
    seg = make_segmenter(cfg, types.SimpleNamespace(masks_dir=tmp_path))
    assert isinstance(seg, _YoloOnnxSegmenter) and seg.conf_threshold == 0.3 and seg.classes == ("apple",)
    assert seg.mask_mode == cfg.onnx.mask_mode


def test_import_does_not_load_onnxruntime():
    code = "import sys, fruittrack.segmentation.onnx_yolo; print('onnxruntime' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# --------------------------------------------------------------------------------------------- the real model


def _iou(a, b):
    iw = np.clip(np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0]), 0, None)
    ih = np.clip(np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1]), 0, None)
    inter = iw * ih
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    return inter / (area_a[:, None] + area_b[None, :] - inter)


@pytest.fixture(scope="module")
def apple_ultralytics_settings():
    return YoloOnnxSegmenter(MODEL, conf_threshold=0.25, iou_threshold=0.7)


@needs_model_and_data
@pytest.mark.parametrize("frame_index", [0, 1])
def test_real_model_matches_ultralytics_reference(apple_ultralytics_settings, frame_index):
    from scipy.optimize import linear_sum_assignment

    from fruittrack.io import read_rgb

    ref = json.loads(REFERENCE.read_text())["frames"][frame_index]
    det = apple_ultralytics_settings(read_rgb(ORCHARD / ref["image"]))
    assert det.masks.shape[1:] == tuple(ref["orig_shape"])
    rb = np.array([d["xyxy"] for d in ref["detections"]], float)
    ra = np.array([d["mask_area_px"] for d in ref["detections"]], float)
    assert abs(len(det) - len(rb)) <= 2
    iou = _iou(rb, det.boxes_xyxy.astype(float))
    r, c = linear_sum_assignment(-iou)  # one-to-one
    assert len(r) == len(rb) and iou[r, c].min() >= 0.9
    areas = det.masks.reshape(len(det), -1).sum(axis=1)[c]
    rel = np.abs(areas / ra[r] - 1)
    assert rel.max() <= 0.10, f"mask areas differ by up to {rel.max():.1%}"
    conf = np.array([d["conf"] for d in ref["detections"]])[r]
    assert np.abs(det.scores[c] - conf).max() < 0.002


@needs_model_and_data
def test_real_model_finds_annotated_apples_at_default_conf():
    """Default conf_threshold (0.5, the map pipeline's): >= 85% of the 26 annotated apples, box IoU >= 0.5."""
    from fruittrack.config import OnnxConfig
    from fruittrack.io import read_rgb

    cfg = OnnxConfig()
    seg = YoloOnnxSegmenter(MODEL, conf_threshold=cfg.conf_threshold, iou_threshold=cfg.iou_threshold)
    seq = ORCHARD / "t121804"
    with open(seq / "boxes.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["id"] not in ("18", "19")]  # 18, 19: tennis balls
    assert len(rows) == 26
    gt = np.array([[float(r["x"]), float(r["y"]), float(r["x"]) + float(r["w"]), float(r["y"]) + float(r["h"])]
                   for r in rows])
    det = seg(read_rgb(seq / "rgb" / "000000.png"))
    found = (_iou(gt, det.boxes_xyxy.astype(float)).max(axis=1) >= 0.5).sum()
    assert found / len(gt) >= 0.85, f"found {found} of {len(gt)}"
