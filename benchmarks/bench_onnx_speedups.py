"""Speed-ups of the ONNX segmenter (issue 19) beside their accuracy against the FP32 model's own predictions.

    .venv/bin/python benchmarks/bench_onnx_speedups.py [--rounds 5] [--sim-frames 24] [--model PATH] [--threads N]

Variants: onnxruntime session options on the FP32 model (graph optimisation level, intra-op threads, spinning,
IO binding), and the models ``fruittrack quantize`` writes (INT8 dynamic, INT8 static QDQ calibrated on frames of
the same sequence -- by default with the first and the last convolutions FP32, and for comparison with every
convolution INT8 (``fp32_first_last: false``) --, the input fitted to the frames' aspect, scaled down from the
smallest fruit's size). Two frame sets: simulated 640x480 frames (``fruittrack simulate``) and the two real
orchard frames (1920x1080). ``--threads``: onnxruntime intra-op threads of every variant (default: the
segmenter's own, ``segmentation.onnx.threads``).

Speed: ms per frame of the whole segmenter call (letterbox, inference, decoding at the image resolution) and of
the inference alone; the variants take turns frame by frame, and the best of --rounds is reported beside the
median (other agents share the machine: the load is printed and recorded). Accuracy, against the FP32 model at
the same thresholds (conf 0.5): detections matched one to one by box IoU (Hungarian), recall = share of the FP32
detections matched with box IoU >= 0.5, precision likewise, mean box IoU and mean mask IoU of the matched pairs.
Appends to benchmarks/results/onnx_speedups.json (with the machine), writes the tables to onnx_speedups.md.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from common import ROOT, machine, record, simulated_session

SHARED = Path(os.environ.get("FRUITTRACK_SHARED", ROOT.parent / "shared"))
MODEL = SHARED / "models" / "apple_yolov8n_seg.onnx"
ORCHARD = [SHARED / "data" / "grap_orchard" / s for s in ("t121804", "t123505")]

# name -> (quantize settings or None for the FP32 file, session options)
MODELS = {
    "fp32": None,
    "int8 dynamic": {"method": "dynamic"},
    "int8 static": {"method": "static"},  # the default: first and last convolutions FP32
    "int8 static, all convs INT8": {"method": "static", "fp32_first_last": False},
    "fp32 fit": {"method": "none", "fit_input_to_frames": True},
    "int8 static fit": {"method": "static", "fit_input_to_frames": True},
    "int8 static fit, all convs INT8": {"method": "static", "fit_input_to_frames": True, "fp32_first_last": False},
    "int8 static fit, fruit>=24px": {"method": "static", "fit_input_to_frames": True, "min_fruit_px": 24.0},
}
SESSIONS = {  # on the FP32 model: onnxruntime's options (the segmenter's own: all, 2 threads, no spinning)
    "fp32 opt basic": {"level": "ORT_ENABLE_BASIC"},
    "fp32 opt disabled": {"level": "ORT_DISABLE_ALL"},
    "fp32 1 thread": {"threads": 1},
    "fp32 spinning": {"spin": "1"},
    "fp32 io binding": {"io_binding": True},
    "fp32 parallel, 2 inter-op": {"parallel": True},
}


def session(path: Path, level: str = "ORT_ENABLE_ALL", threads: int = 2, spin: str = "0", parallel: bool = False):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = threads, 2 if parallel else 1
    so.execution_mode = ort.ExecutionMode.ORT_PARALLEL if parallel else ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = getattr(ort.GraphOptimizationLevel, level)
    so.log_severity_level = 3
    so.add_session_config_entry("session.intra_op.allow_spinning", spin)
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


class IoBound:
    """``session.run`` through an IO binding whose output buffers onnxruntime allocates once and reuses."""

    def __init__(self, sess):
        self.sess, self.binding = sess, sess.io_binding()
        for o in sess.get_outputs():
            self.binding.bind_output(o.name)

    def run(self, names, feeds):
        (name, x), = feeds.items()
        self.binding.bind_cpu_input(name, x)
        self.sess.run_with_iobinding(self.binding)
        return self.binding.copy_outputs_to_cpu()

    def __getattr__(self, k):
        return getattr(self.sess, k)


def build_variants(calib: Path, tmp: Path, model: Path, threads: int) -> dict:
    """The segmenters of every variant for the frames of ``calib`` (models quantised on those frames), run with
    ``threads`` intra-op threads (the "1 thread" variant with one)."""
    from fruittrack.config import Config, OnnxConfig

    ocfg = OnnxConfig()
    ocfg.threads = threads
    from fruittrack.segmentation.onnx_yolo import YoloOnnxSegmenter
    from fruittrack.segmentation.onnx_yolo.quantize import quantize_sequence

    out = {}
    for name, q in MODELS.items():
        path = model
        if q is not None:
            cfg = Config()
            for k, v in q.items():
                setattr(cfg.quantize, k, v)
            path = tmp / f"{calib.name}_{name.replace(' ', '_').replace(',', '').replace('>=', 'ge')}.onnx"
            rep = quantize_sequence(model, calib, path, cfg)
            print(f"  {name}: input {rep.input_hw[1]}x{rep.input_hw[0]}, smallest fruit "
                  f"{rep.smallest_fruit_px or 0:.0f} px", flush=True)
        out[name] = YoloOnnxSegmenter(path, ocfg)
    for name, opts in SESSIONS.items():
        seg = YoloOnnxSegmenter(model, ocfg)
        sess = session(model, **{"threads": threads, **{k: v for k, v in opts.items() if k != "io_binding"}})
        seg._session = IoBound(sess) if opts.get("io_binding") else sess  # benchmark only: swap the session
        out[name] = seg
    return out


def frames_index(frames: list, f) -> int:
    return next(i for i, g in enumerate(frames) if g is f)


def match(ref, det, masks: bool = True) -> dict:
    """One-to-one matching of ``det`` to the reference detections by box IoU: counts and mean IoUs."""
    from scipy.optimize import linear_sum_assignment

    a, b = ref.boxes_xyxy.astype(float), det.boxes_xyxy.astype(float)
    if len(a) == 0 or len(b) == 0:
        return {"ref": len(a), "det": len(b), "matched": 0, "box_iou": [], "mask_iou": []}
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area = lambda x: (x[:, 2] - x[:, 0]) * (x[:, 3] - x[:, 1])  # noqa: E731
    iou = inter / (area(a)[:, None] + area(b)[None] - inter)
    r, c = linear_sum_assignment(-iou)
    ok = iou[r, c] >= 0.5
    r, c = r[ok], c[ok]
    mask_iou = []
    for i, j in zip(r, c) if masks else ():
        m1, m2 = ref.masks[i], det.masks[j]
        union = np.count_nonzero(m1 | m2)
        mask_iou.append(np.count_nonzero(m1 & m2) / union if union else 1.0)
    return {"ref": len(a), "det": len(b), "matched": len(r), "box_iou": iou[r, c].tolist(), "mask_iou": mask_iou}


def annotated_boxes(folder: Path):
    """The orchard frame's annotated apples (boxes.csv, xywh pixels; the tennis balls 18 and 19 left out) as a
    Detections-like object with boxes only, or None."""
    import csv
    from types import SimpleNamespace

    path = folder / "boxes.csv"
    if not path.is_file():
        return None
    rows = [r for r in csv.DictReader(path.open()) if r["id"] not in ("18", "19")]
    b = np.array([[float(r["x"]), float(r["y"]), float(r["x"]) + float(r["w"]), float(r["y"]) + float(r["h"])]
                  for r in rows]).reshape(-1, 4)
    return SimpleNamespace(boxes_xyxy=b, masks=None)


def gt_recall(gt, det) -> tuple[int, int]:
    """(annotated fruits matched by a detection with box IoU >= 0.5, annotated fruits)."""
    m = match(gt, det, masks=False)
    return m["matched"], m["ref"]


def measure(segs: dict, frames: list, rounds: int, gts: list | None = None) -> dict:
    """Per variant: call / inference ms (min and median over rounds x frames, variants interleaved) and the
    accuracy against ``fp32`` on every frame (and against the annotated boxes ``gts`` where given)."""
    times = {k: {"call": [], "infer": []} for k in segs}
    acc = {k: [] for k in segs}
    gt_hits = {k: [0, 0] for k in segs}
    for s in segs.values():
        s(frames[0])  # warm-up
    for r in range(rounds):
        for f in frames:
            ref = None
            for name, seg in segs.items():
                t0 = time.perf_counter()
                det = seg(f)
                times[name]["call"].append(1e3 * (time.perf_counter() - t0))
                times[name]["infer"].append(seg.last_timing["inference_ms"])
                if r == 0:
                    ref = det if name == "fp32" else ref
                    acc[name].append(match(ref, det))
                    if gts is not None and gts[frames_index(frames, f)] is not None:
                        hit, total = gt_recall(gts[frames_index(frames, f)], det)
                        gt_hits[name][0] += hit
                        gt_hits[name][1] += total
    out = {}
    for name in segs:
        m = acc[name]
        n_ref, n_det, n_m = (sum(x[k] for x in m) for k in ("ref", "det", "matched"))
        box = [v for x in m for v in x["box_iou"]]
        mask = [v for x in m for v in x["mask_iou"]]
        seg = segs[name]
        out[name] = {
            "input": f"{seg.in_w}x{seg.in_h}",
            "call_ms_min": round(min(times[name]["call"]), 1),
            "call_ms_median": round(statistics.median(times[name]["call"]), 1),
            "infer_ms_min": round(min(times[name]["infer"]), 1),
            "infer_ms_median": round(statistics.median(times[name]["infer"]), 1),
            "fp32_detections": n_ref, "detections": n_det,
            "recall_pct": round(100 * n_m / max(n_ref, 1), 1), "precision_pct": round(100 * n_m / max(n_det, 1), 1),
            "mean_box_iou": round(float(np.mean(box)), 4) if box else None,
            "mean_mask_iou": round(float(np.mean(mask)), 4) if mask else None,
            "min_mask_iou": round(float(np.min(mask)), 4) if mask else None,
            "annotated_recall": f"{gt_hits[name][0]}/{gt_hits[name][1]}" if gt_hits[name][1] else "",
        }
    return out


def table(name: str, res: dict, load: tuple) -> str:
    lines = [f"### {name} (load average {load[0]:.2f} -> {load[1]:.2f} on {os.cpu_count()} cores)", "",
             "| variant | input | call ms min / median | inference ms min / median | frames/s (min call) | "
             "recall % | precision % | mean box IoU | mean mask IoU | min mask IoU | annotated apples found |",
             "|---" * 11 + "|"]
    for v, r in res.items():
        lines.append(f"| {v} | {r['input']} | {r['call_ms_min']} / {r['call_ms_median']} | {r['infer_ms_min']} / "
                     f"{r['infer_ms_median']} | {1000 / r['call_ms_min']:.1f} | {r['recall_pct']} | "
                     f"{r['precision_pct']} | {r['mean_box_iou']} | {r['mean_mask_iou']} | {r['min_mask_iou']} | "
                     f"{r['annotated_recall']} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=MODEL)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--sim-frames", type=int, default=24)
    ap.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads (default: the "
                    "segmenter's own)")
    args = ap.parse_args()
    from fruittrack.config import OnnxConfig

    threads = OnnxConfig().threads if args.threads is None else args.threads
    if not args.model.is_file() or not all(p.is_dir() for p in ORCHARD):
        print(f"needs {args.model} and {ORCHARD[0].parent} (the shared model and data)", file=sys.stderr)
        return 2
    from fruittrack.io import Sequence

    sim = simulated_session(f"bench_onnx_{args.sim_frames}", args.sim_frames)[0]
    sets = {"simulated 640x480": (sim, [Sequence(sim).read_rgb(i) for i in range(args.sim_frames)], None),
            "orchard 1920x1080": (ORCHARD[0], [Sequence(p).read_rgb(0) for p in ORCHARD],
                                  [annotated_boxes(p) for p in ORCHARD])}
    results, md = {}, []
    with tempfile.TemporaryDirectory() as tmp:
        for name, (calib, frames, gts) in sets.items():
            print(f"{name}: quantising on {calib}", flush=True)
            segs = build_variants(calib, Path(tmp), args.model, threads)
            load0 = os.getloadavg()
            res = measure(segs, frames, args.rounds, gts)
            load = (load0[0], os.getloadavg()[0])
            results[name] = {"results": res, "frames": len(frames), "load_average_1min": [round(x, 2) for x in load]}
            md.append(table(name, res, load))
            print(md[-1], flush=True)
    path = record("onnx_speedups", {"benchmark": "onnx_speedups", "rounds": args.rounds, "threads": threads,
                                    "sets": results})
    md_path = path.with_suffix(".md")
    cmd = f"benchmarks/bench_onnx_speedups.py --rounds {args.rounds} --sim-frames {args.sim_frames}"
    cmd += f" --threads {args.threads}" if args.threads is not None else ""
    md_path.write_text(f"## ONNX segmenter speed-ups against FP32 (`{cmd}`, {machine()['cpu']}, "
                       f"{machine()['date']}; onnxruntime intra-op threads {threads})\n\n" + "\n\n".join(md)
                       + "\n")
    print(f"recorded in {path} and {md_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
