"""What the benchmark runs: the regimes, the association variants and detectors, the noise levels of Table VI, and
the sizes of the full and quick modes."""

from __future__ import annotations

from pathlib import Path

from common import ROOT, WORK

BASE = WORK / "paper_tables"
ONNX_MODEL = ROOT.parent / "shared" / "models" / "apple_yolov8n_seg.onnx"
SCRIPT = Path(__file__).resolve().parents[1] / "paper_tables.py"  # the CLI; re-run with --_timed as a subprocess

REGIMES = {"easy": 0.03, "hard": 0.17}  # mean displacement between sessions (fruittrack.simulation.REGIMES)

# Association variants. "paper" variants are the rules of the paper / the authors' code; "fruittrack" is the default
# configuration of this package (post-session fragment merging, one-to-one Hungarian inter-session assignment).
VARIANTS = {
    "centers2d": {"label": "Centers2d", "method": "centers2d",
                  "sets": ["tracking.method=centers2d", "tracking.merge_fragments=false"]},
    "iou": {"label": "IoU", "method": "iou", "sets": ["tracking.method=iou", "tracking.merge_fragments=false"]},
    "centers3d_paper": {"label": "Centers3d, paper rule (greedy, no merging)", "method": "centers3d",
                        "sets": ["tracking.method=centers3d", "tracking.merge_fragments=false",
                                 "association.final_assignment=greedy"]},
    "centers3d": {"label": "Centers3d, fruittrack default (Ours)", "method": "centers3d",
                  "sets": ["tracking.method=centers3d"]},
    "centers2d_merge": {"label": "Centers2d + fragment merging", "method": "centers2d",
                        "sets": ["tracking.method=centers2d", "tracking.merge_fragments=true"]},
    "iou_merge": {"label": "IoU + fragment merging", "method": "iou",
                  "sets": ["tracking.method=iou", "tracking.merge_fragments=true"]},
}
BLOCKS = {
    "emulator": {"label": "YOLO emulator (recall 0.5, precision ~0.9)", "sets": ["segmentation.method=emulator"],
                 "variants": ["centers2d", "iou", "centers3d_paper", "centers3d", "centers2d_merge", "iou_merge"]},
    "masks": {"label": "GT masks (perfect detections)", "sets": ["segmentation.method=masks"],
              "variants": ["centers2d", "iou", "centers3d_paper", "centers3d"]},
}
OURS = "centers3d"  # the variant the noise runs, Table V and the headline comparisons use
CPU_PART = ("points", "odometry", "tracking", "mapping")  # the stages the authors' code's 17 ms/frame covers
NOISE_LEVELS = [(0.01, 0.05), (0.05, 0.10), (0.10, 0.30)]  # (sigma m, invalid fraction): paper Table VI


def mode_settings(args) -> dict:
    if args.quick:
        s = {"mode": "quick", "row_length_m": 1.5, "seeds": 1, "noise_runs": 2, "long_row_m": 3.0,
             "scaling_lengths_m": [1.0, 2.0, 3.0], "onnx_frames": 30}
    else:
        s = {"mode": "full", "row_length_m": 6.0, "seeds": 3, "noise_runs": 5, "long_row_m": 30.0,
             "scaling_lengths_m": [5.0, 10.0, 20.0, 30.0], "onnx_frames": 150}
    if args.seeds is not None:
        s["seeds"] = args.seeds
    if args.noise_runs is not None:
        s["noise_runs"] = args.noise_runs
    s["onnx"] = (not args.no_onnx) and ONNX_MODEL.is_file()
    return s
