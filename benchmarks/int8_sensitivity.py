"""Why static INT8 loses detections, and what each quantisation recipe keeps (issue 19; docs/STATUS.md session 11).

    .venv/bin/python benchmarks/int8_sensitivity.py [--sets orchard,sim] [--sim-frames 16] [--no-blocks]

Against the FP32 model's own detections (conf 0.5, box IoU >= 0.5, Hungarian; as bench_onnx_speedups.py), on the
two orchard frames (calibrated on t121804, as ``fruittrack quantize --calib t121804``) and on simulated 640x480
frames (calibrated on all of them), at the model's 640x640 and at the frames' fitted size (FP32 reference at the
same size):

* **blocks**: one block of the network (``/model.K/``) quantised, the rest FP32; the mean shift of the class
  score's logit at the anchors the FP32 model scores 0.3-0.8, run with onnxruntime's integer kernels (graph
  optimisation on, what a user gets) and without them (optimisation off: dequantise, FP32 convolution, quantise,
  i.e. the INT8 grid alone). 640x640 only.
* **recipes**: recall, precision, mean mask IoU, the mean shift of the score (FP32 score > 0.3) and the inference
  ms (one intra-op thread, median over the frames; under whatever load the machine has: printed).

Deterministic apart from the times. Writes benchmarks/results/int8_sensitivity.md.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_onnx_speedups import MODEL, ORCHARD, match
from common import ROOT, machine, simulated_session


def recipes():
    from onnxruntime.quantization import CalibrationMethod, QuantType

    both = "first_last"
    return {  # name -> (FP32 nodes beyond the decode tail, quantize_static keyword overrides, graph optimisation)
        "all convs INT8 (session 10)": ([], {}, True),
        "all convs INT8, run without integer kernels": ([], {}, False),
        "first + last convs FP32 (default)": ([both], {}, True),
        "first conv FP32": (["first"], {}, True),
        "last convs FP32": (["last"], {}, True),
        "class-score convs FP32 (cv3.*.2)": ([r"^/model\.22/cv3\.\d/cv3\.\d\.2/"], {}, True),
        "reduce_range (7-bit weights)": ([], {"reduce_range": True}, True),
        "u8 weights (U8U8)": ([], {"weight_type": QuantType.QUInt8}, True),
        "s8 activations (S8S8)": ([], {"activation_type": QuantType.QInt8}, True),
        "ActivationSymmetric": ([], {"extra_options": {"ActivationSymmetric": True}}, True),
        "CalibMovingAverage": ([], {"extra_options": {"CalibMovingAverage": True}}, True),
        "entropy calibration": ([], {"calibrate_method": CalibrationMethod.Entropy}, True),
        "percentile calibration": ([], {"calibrate_method": CalibrationMethod.Percentile}, True),
    }


class Bench:
    """One frame set at one input size: the prepared FP32 model, its detections and raw outputs."""

    def __init__(self, tmp: Path, name: str, frames: list, calib: list, hw: tuple[int, int]):
        import onnx
        from onnxruntime.quantization.shape_inference import quant_pre_process

        from fruittrack.config import OnnxConfig
        from fruittrack.segmentation.onnx_yolo.quantize import resize_input

        self.tmp, self.name, self.frames, self.calib, self.hw = tmp, name, frames, calib, hw
        self.ocfg = OnnxConfig()
        self.ocfg.threads = 1
        model = onnx.load(str(MODEL))
        if hw != (640, 640):
            resize_input(model, *hw, MODEL)
        self.fp32 = tmp / f"{name}_{hw[0]}_fp32.onnx"
        onnx.save(model, str(self.fp32))
        self.pre = tmp / f"{name}_{hw[0]}_pre.onnx"
        quant_pre_process(str(self.fp32), str(self.pre), skip_symbolic_shape=True)
        self.ref_raw, self.ref, _ = self.run(self.fp32)
        self.ref_scores = np.concatenate([o[0][0, 4] for o, _ in self.ref_raw])

    def session(self, path: Path, optimise: bool = True):
        import onnxruntime as ort

        from fruittrack.segmentation.onnx_yolo import YoloOnnxSegmenter

        seg = YoloOnnxSegmenter(path, self.ocfg)
        if not optimise:
            so = ort.SessionOptions()
            so.intra_op_num_threads, so.log_severity_level = 1, 3
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
            seg._session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        return seg

    def run(self, path: Path, optimise: bool = True):
        seg = self.session(path, optimise)
        raw, ms = [], []
        for rgb in self.frames:
            t, lb = seg.preprocess(rgb)
            t0 = time.perf_counter()
            raw.append((seg.run(t), lb))
            ms.append(1e3 * (time.perf_counter() - t0))
        return raw, [seg.postprocess(o, lb) for o, lb in raw], statistics.median(ms)

    def quantise(self, fp32_nodes: list[str], overrides: dict) -> Path:
        import onnx
        from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

        from fruittrack.segmentation.onnx_yolo.quantize import _Calibration, decode_tail, first_last_convs

        m = onnx.load(str(self.pre))
        seg = self.session(self.pre)
        names = [n.name for n in m.graph.node]
        ends = set(first_last_convs(m))
        exclude = decode_tail(m)
        for spec in fp32_nodes:
            if spec == "first_last":
                exclude += sorted(ends)
            elif spec in ("first", "last"):  # the first block's nodes / the others
                exclude += [n for n in ends if (n.startswith("/model.0/")) == (spec == "first")]
            else:
                exclude += [n for n in names if re.search(spec, n)]
        kw = dict(quant_format=QuantFormat.QDQ, per_channel=True, activation_type=QuantType.QUInt8,
                  weight_type=QuantType.QInt8, calibrate_method=CalibrationMethod.MinMax)
        kw.update(overrides)
        out = self.tmp / "q.onnx"
        quantize_static(str(self.pre), str(out), _Calibration(seg.input_name, [seg.preprocess(f)[0]
                                                                              for f in self.calib]),
                        nodes_to_exclude=exclude, **kw)
        return out

    def score_shift(self, raw, lo: float, hi: float, logit: bool = False) -> float:
        s = np.concatenate([o[0][0, 4] for o, _ in raw])
        r = self.ref_scores
        sel = (r > lo) & (r < hi)
        if logit:
            f = lambda x: np.log(np.clip(x, 1e-6, 1 - 1e-6) / np.clip(1 - x, 1e-6, 1))  # noqa: E731
            return float(np.mean(f(s[sel]) - f(r[sel])))
        return float(np.mean(s[sel] - r[sel]))

    def metrics(self, dets) -> dict:
        m = [match(a, b) for a, b in zip(self.ref, dets)]
        n_ref, n_det, n_m = (sum(x[k] for x in m) for k in ("ref", "det", "matched"))
        mask = [v for x in m for v in x["mask_iou"]]
        return {"recall": 100 * n_m / max(n_ref, 1), "precision": 100 * n_m / max(n_det, 1),
                "mask_iou": float(np.mean(mask)) if mask else float("nan"), "ref": n_ref, "det": n_det}


def blocks(b: Bench) -> list[str]:
    import onnx

    names = [n.name for n in onnx.load(str(MODEL)).graph.node]
    ks = sorted({int(m.group(1)) for n in names if (m := re.match(r"^/model\.(\d+)/", n))})
    lines = [f"### {b.name} {b.hw[1]}x{b.hw[0]}: one block INT8, the rest FP32 (mean logit shift of the score at "
             "the anchors FP32 scores 0.3-0.8)", "", "| block | ops | integer kernels | without them | recall % |",
             "|---|---|---|---|---|"]
    ops = {k: "/".join(sorted({n.op_type for n in onnx.load(str(MODEL)).graph.node
                                if n.name.startswith(f"/model.{k}/")})) for k in ks}
    for k in ks:
        q = b.quantise([f"^/(?!model\\.{k}/)"], {})
        raw, dets, _ = b.run(q)
        raw_u, _, _ = b.run(q, optimise=False)
        lines.append(f"| model.{k} | {ops[k][:48]} | {b.score_shift(raw, .3, .8, True):+.3f} | "
                     f"{b.score_shift(raw_u, .3, .8, True):+.3f} | {b.metrics(dets)['recall']:.1f} |")
        print(lines[-1], flush=True)
    return lines


def recipe_table(b: Bench) -> list[str]:
    _, _, ms32 = b.run(b.fp32)
    lines = [f"### {b.name} {b.hw[1]}x{b.hw[0]} (FP32 reference at this size: {sum(len(d) for d in b.ref)} "
             f"detections on {len(b.frames)} frames, {ms32:.0f} ms; load average {os.getloadavg()[0]:.2f})", "",
             "| recipe | recall % | precision % | mean mask IoU | score shift (FP32 > 0.3) | inference ms, 1 thread |",
             "|---|---|---|---|---|---|"]
    for name, (nodes, kw, optimise) in recipes().items():
        q = b.quantise(nodes, kw)
        raw, dets, ms = b.run(q, optimise)
        m = b.metrics(dets)
        lines.append(f"| {name} | {m['recall']:.1f} | {m['precision']:.1f} | {m['mask_iou']:.4f} | "
                     f"{b.score_shift(raw, .3, 1.01):+.4f} | {ms:.0f} |")
        print(lines[-1], flush=True)
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sets", default="orchard,sim")
    ap.add_argument("--sim-frames", type=int, default=16)
    ap.add_argument("--no-blocks", action="store_true", help="skip the block-by-block table")
    args = ap.parse_args()
    if not MODEL.is_file() or not all(p.is_dir() for p in ORCHARD):
        print(f"needs {MODEL} and {ORCHARD[0].parent} (the shared model and data)", file=sys.stderr)
        return 2
    import logging

    logging.getLogger("onnxruntime").setLevel(logging.ERROR)
    logging.getLogger().setLevel(logging.ERROR)
    from fruittrack.io import Sequence

    sets = {}
    if "orchard" in args.sets:
        f = [Sequence(p).read_rgb(0) for p in ORCHARD]
        sets["orchard"] = (f, f[:1], [(640, 640), (384, 640)])
    if "sim" in args.sets:
        sim = simulated_session(f"bench_onnx_{args.sim_frames}", args.sim_frames)[0]
        f = [Sequence(sim).read_rgb(i) for i in range(args.sim_frames)]
        sets["simulated"] = (f, f, [(640, 640), (480, 640)])
    md = [f"## INT8 sensitivity and recipes (`benchmarks/int8_sensitivity.py --sets {args.sets}`, "
          f"{machine()['cpu']}, {machine()['date']})", ""]
    with tempfile.TemporaryDirectory() as tmp:
        for name, (frames, calib, sizes) in sets.items():
            for k, hw in enumerate(sizes):
                b = Bench(Path(tmp), name, frames, calib, hw)
                if k == 0 and not args.no_blocks:
                    md += blocks(b) + [""]
                md += recipe_table(b) + [""]
    out = ROOT / "benchmarks" / "results" / "int8_sensitivity.md"
    out.write_text("\n".join(md))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
