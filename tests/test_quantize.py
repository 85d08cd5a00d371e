"""``fruittrack quantize`` (segmentation/onnx_yolo/quantize.py): the input-size rewrite, the FP32 decode tail, the
first and last convolutions kept FP32, the input size rule and the command end to end on the shared apple model."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx", reason="the onnx package is needed to read and write models")
from onnx import numpy_helper  # noqa: E402
from conftest import DATA, MODELS, needs_shared  # noqa: E402

from fruittrack.cli import main  # noqa: E402
from fruittrack.config import Config, OnnxConfig  # noqa: E402
from fruittrack.io import read_rgb  # noqa: E402
from fruittrack.segmentation.onnx_yolo.quantize import (anchor_grid, calibration_indices, decode_tail,  # noqa: E402
                                                        first_last_convs, input_size_for, quantize_model)

MODEL = MODELS / "apple_yolov8n_seg.onnx"
ORCHARD = DATA / "grap_orchard" / "t121804"
needs_model = needs_shared(MODEL, ORCHARD)


def test_input_size_rule():
    # off: the model's own input, whatever the fruit size
    assert input_size_for((480, 640), (640, 640), False, 13.0, 0.0) == (640, 640)
    # the frames' aspect at the letterbox scale (no pad rows)
    assert input_size_for((480, 640), (640, 640), True, None, 0.0) == (480, 640)
    assert input_size_for((1080, 1920), (640, 640), True, None, 0.0) == (384, 640)  # 360 rounded up to 32
    # fruits of 48 px across keep 24 px at half the scale; never scaled up for small fruits
    assert input_size_for((480, 640), (640, 640), True, 48.0, 24.0) == (256, 320)
    assert input_size_for((480, 640), (640, 640), False, 48.0, 24.0) == (320, 320)
    assert input_size_for((480, 640), (640, 640), True, 13.0, 24.0) == (480, 640)
    assert list(calibration_indices(100, 4)) == [0, 33, 66, 99] and list(calibration_indices(3, 16)) == [0, 1, 2]


@needs_model
def test_anchor_grid_is_the_exported_one_and_the_decode_tail_stays_fp32():
    m = onnx.load(str(MODEL))
    arrays = [numpy_helper.to_array(i) for i in m.graph.initializer]
    points, strides = anchor_grid(640, 640)
    assert any(a.shape == points.shape and np.array_equal(a, points) for a in arrays)
    assert any(a.shape == strides.shape and np.array_equal(a, strides) for a in arrays)
    tail = set(decode_tail(m))
    final = {n.name for n in m.graph.node if "output0" in n.output}
    assert final <= tail  # the concatenation of pixels and scores
    assert "/model.22/dfl/conv/Conv" in tail  # the DFL's fixed expectation
    convs = [n.name for n in m.graph.node if n.op_type == "Conv" and "dfl" not in n.name]
    assert convs and not tail & set(convs)  # every learnt convolution is quantised


def test_first_and_last_convolutions_are_found_from_the_graph():
    """A small graph: image -> conv + SiLU -> conv + ReLU -> conv -> output, and a second output after a conv and a
    reshape. The first conv with its SiLU and every conv that no other conv follows are named; nothing else."""
    from onnx import TensorProto, helper

    def conv(name, x, y, cin, cout):
        w = numpy_helper.from_array(np.full((cout, cin, 1, 1), 0.1, np.float32), f"{name}.w")
        return helper.make_node("Conv", [x, f"{name}.w"], [y], name=name), w

    nodes, inits = [], []
    for args in (("c0", "images", "a", 3, 4), ("c1", "s", "b", 4, 4), ("c2", "r", "out", 4, 2),
                 ("c3", "r", "m", 4, 2)):
        n, w = conv(*args)
        nodes.append(n)
        inits.append(w)
    nodes[1:1] = [helper.make_node("Sigmoid", ["a"], ["sa"], name="sig"),
                  helper.make_node("Mul", ["a", "sa"], ["s"], name="mul")]
    nodes.insert(4, helper.make_node("Relu", ["b"], ["r"], name="relu"))
    shape = numpy_helper.from_array(np.array([1, -1], np.int64), "shape")
    nodes.append(helper.make_node("Reshape", ["m", "shape"], ["out2"], name="reshape"))
    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, 8, 8])],
                          [helper.make_tensor_value_info("out", TensorProto.FLOAT, None),
                           helper.make_tensor_value_info("out2", TensorProto.FLOAT, None)], inits + [shape])
    m = helper.make_model(g)
    assert first_last_convs(m) == ["c0", "sig", "mul", "c2", "c3"]
    assert decode_tail(m) == ["reshape"]


@needs_model
def test_the_apple_models_first_and_last_convolutions():
    m = onnx.load(str(MODEL))
    ends = set(first_last_convs(m))
    head = {f"/model.22/{b}.{i}/{b}.{i}.2/Conv" for b in ("cv2", "cv3", "cv4") for i in range(3)}
    assert ends == {"/model.0/conv/Conv", "/model.0/act/Sigmoid", "/model.0/act/Mul",
                    "/model.22/proto/cv3/conv/Conv"} | head
    assert not ends & set(decode_tail(m))


@needs_model
def test_static_int8_keeps_both_ends_fp32_and_the_fp32_models_detections(tmp_path):
    """The default static recipe on the real orchard frame: the first convolution and the last ones before the
    outputs keep FP32 weights and the class logits are not quantised, every other learnt convolution reads INT8
    weights; against the FP32 model, at least 98 % of its detections (conf 0.5, box IoU >= 0.5) with mean mask IoU
    >= 0.9. All convolutions INT8 lost 3 of its 58 detections here (onnxruntime's AVX2 kernel without VNNI)."""
    from fruittrack.segmentation.onnx_yolo import YoloOnnxSegmenter

    rgb = read_rgb(ORCHARD / "rgb" / "000000.png")
    cfg = Config().quantize
    assert cfg.method == "static" and cfg.fp32_first_last
    out = tmp_path / "int8.onnx"
    quantize_model(MODEL, out, [rgb], cfg, OnnxConfig())
    q = onnx.load(str(out))
    produced_by = {o: n.op_type for n in q.graph.node for o in n.output}
    floats = {i.name for i in q.graph.initializer if i.data_type == onnx.TensorProto.FLOAT}
    consumers = {}
    for n in q.graph.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n.op_type)
    ends = {n for n in first_last_convs(onnx.load(str(MODEL))) if n.endswith("Conv")}
    convs = {n.name: n for n in q.graph.node if n.op_type == "Conv" and "dfl" not in n.name}
    assert ends <= set(convs) and len(convs) > len(ends) + 50
    for name, node in convs.items():
        if name in ends:
            assert node.input[1] in floats, name  # FP32 weights
        else:
            assert produced_by.get(node.input[1]) == "DequantizeLinear", name  # INT8 weights
    for i in range(3):  # the class logits go to the FP32 decode unquantised
        assert "QuantizeLinear" not in consumers[f"/model.22/cv3.{i}/cv3.{i}.2/Conv_output_0"]

    ref = YoloOnnxSegmenter(MODEL, OnnxConfig())(rgb)
    det = YoloOnnxSegmenter(out, OnnxConfig())(rgb)
    found, mask_iou = 0, []
    for k, box in enumerate(ref.boxes_xyxy):
        lt = np.maximum(box[:2], det.boxes_xyxy[:, :2])
        rb = np.minimum(box[2:], det.boxes_xyxy[:, 2:])
        inter = np.prod(np.clip(rb - lt, 0, None), axis=1)
        area = lambda x: (x[..., 2] - x[..., 0]) * (x[..., 3] - x[..., 1])  # noqa: E731
        iou = inter / (area(box) + area(det.boxes_xyxy) - inter)
        j = int(iou.argmax())
        if iou[j] >= 0.5:
            found += 1
            a, b = ref.masks[k], det.masks[j]
            mask_iou.append(np.count_nonzero(a & b) / np.count_nonzero(a | b))
    assert len(ref) > 30 and found >= 0.98 * len(ref), (found, len(ref))
    assert len(det) <= 1.05 * len(ref) and np.mean(mask_iou) >= 0.9, (len(det), np.mean(mask_iou))


def _match_rate(a, b) -> tuple[float, float]:
    """Share of a's boxes with a box of b at IoU >= 0.9, and the worst best-IoU."""
    best = []
    for box in a.boxes_xyxy:
        lt = np.maximum(box[:2], b.boxes_xyxy[:, :2])
        rb = np.minimum(box[2:], b.boxes_xyxy[:, 2:])
        inter = np.prod(np.clip(rb - lt, 0, None), axis=1)
        area = lambda x: (x[..., 2] - x[..., 0]) * (x[..., 3] - x[..., 1])  # noqa: E731
        best.append(float((inter / (area(box) + area(b.boxes_xyxy) - inter)).max()))
    return float(np.mean(np.array(best) >= 0.9)), min(best)


@needs_model
def test_fitted_input_finds_the_same_fruits(tmp_path):
    """The rewritten 640x384 graph (1920x1080 frames) on the real orchard frame: the FP32 model's detections at the
    same places. A wrong anchor grid or stride would move every box."""
    from fruittrack.segmentation.onnx_yolo import YoloOnnxSegmenter

    rgb = read_rgb(ORCHARD / "rgb" / "000000.png")
    cfg = Config().quantize
    cfg.method, cfg.fit_input_to_frames = "none", True
    rep = quantize_model(MODEL, tmp_path / "fit.onnx", [rgb], cfg, OnnxConfig())
    assert rep.input_hw == (384, 640) and 20 < rep.smallest_fruit_px < 80
    ref = YoloOnnxSegmenter(MODEL, OnnxConfig())(rgb)
    fit = YoloOnnxSegmenter(tmp_path / "fit.onnx", OnnxConfig())
    det = fit(rgb)
    assert (fit.in_h, fit.in_w) == (384, 640) and len(ref) > 30
    share, _ = _match_rate(ref, det)
    assert share >= 0.85, share
    assert abs(len(det) - len(ref)) <= 0.15 * len(ref)


@needs_model
def test_quantize_command_writes_a_loadable_model_and_refuses_bad_input(tmp_path, capsys):
    from fruittrack.segmentation.onnx_yolo import YoloOnnxSegmenter

    out = tmp_path / "int8.onnx"
    args = ["quantize", str(MODEL), "--calib", str(ORCHARD), "--out", str(out), "--set", "quantize.method=dynamic"]
    assert main(args) == 0
    assert "dynamic INT8, input 640x640, 1 calibration frames" in capsys.readouterr().out
    rgb = read_rgb(ORCHARD / "rgb" / "000000.png")
    share, _ = _match_rate(YoloOnnxSegmenter(MODEL, OnnxConfig())(rgb), YoloOnnxSegmenter(out, OnnxConfig())(rgb))
    assert share >= 0.8
    assert main(args) == 2  # exists, no --overwrite
    assert "exists" in capsys.readouterr().err
    assert main(["quantize", str(tmp_path / "none.onnx"), "--calib", str(ORCHARD), "--out",
                 str(tmp_path / "x.onnx")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none.onnx" in err[0] and not (tmp_path / "x.onnx").exists()
    assert not list(Path(tmp_path).glob(".*tmp*"))  # no temporary file left behind


@needs_model
def test_quantize_command_names_a_bad_calibration_sequence(tmp_path, capsys):
    out = tmp_path / "int8.onnx"
    assert main(["quantize", str(MODEL), "--calib", str(tmp_path / "no_such_seq"), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no_such_seq" in err[0] and "Traceback" not in err[0]
    assert not out.exists() and not list(Path(tmp_path).glob(".*tmp*"))


@needs_model
def test_quantize_command_says_fp32_for_method_none(tmp_path, capsys):
    out = tmp_path / "fp32.onnx"
    assert main(["quantize", str(MODEL), "--calib", str(ORCHARD), "--out", str(out), "--set",
                 "quantize.method=none"]) == 0
    assert "(FP32, input 640x640, 1 calibration frames" in capsys.readouterr().out
    assert onnx.load(str(out)).graph.input[0].type.tensor_type.shape.dim[2].dim_value == 640
