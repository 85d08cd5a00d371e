"""Per-stage milliseconds, frames/s and peak memory of ``fruittrack map`` on a simulated 640x480 session.

    .venv/bin/python benchmarks/bench_map.py [--frames 300] [--stride 8 4 2] [--onnx MODEL.onnx]

Two settings: fruittrack's defaults, and the authors' paper settings (ICP on the 0.4-1.0 m fruit gate with its
1 cm / 1.5 cm voxels and a fixed pixel grid: what the authors' code's 17 ms/frame on this kind of machine was measured
with). Each runs twice:

* with the prefetch thread (the default): wall-clock ms/frame and frames/s over the whole frame loop, reading and
  segmentation overlapped with the rest;
* without it (``dataset.prefetch_frames=0``): the per-stage times of one thread with nothing running beside it.
  "Without segmentation" is points + odometry + tracking + mapping of this run, the part the authors' C++ core
  covers (no image I/O, no segmentation, no PNG writing).

With --onnx the ONNX model's stage is included (any YOLO-seg export: its time does not depend on what it detects).
The load average is recorded beside the figures: on a shared machine they are upper bounds.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from pathlib import Path

from common import peak_rss_mb, record, simulated_session

SETTINGS = {
    "default": [],
    "reference": ["odometry.depth_max_m=1.0", "dataset.stride_jitter=false"],
}
CPU_STAGES = ("points", "odometry", "tracking", "mapping")


def _run(seq, sets: list[str]):
    from fruittrack.config import load_config
    from fruittrack.pipeline import run_map

    out = Path(tempfile.mkdtemp()) / "map"
    try:
        return run_map(seq, out, load_config(None, sets))
    finally:
        shutil.rmtree(out.parent)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--stride", type=int, nargs="+", default=[8, 4, 2])
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--onnx", type=Path, default=None)
    args = ap.parse_args()

    seq = simulated_session(f"bench_map_{args.frames}", args.frames)[0]
    rows = []
    methods = ["masks"] + (["onnx"] if args.onnx else [])
    for method in methods:
        for settings in args.settings:
            for stride in args.stride:
                sets = [f"dataset.image_stride={stride}", f"segmentation.method={method}", *SETTINGS[settings]]
                if method == "onnx":
                    sets.append(f"segmentation.onnx.model_path={args.onnx}")
                res = _run(seq, sets)
                serial = _run(seq, sets + ["dataset.prefetch_frames=0"])
                total = 1000.0 * res.seconds / max(res.frames, 1)
                excl = sum(serial.stage_ms.get(k, 0.0) for k in CPU_STAGES)
                row = {"segmenter": method, "settings": settings, "stride": stride, "frames": res.frames,
                       "fruits": res.fruits, "ms_per_frame": round(total, 2), "fps": round(1000 / total, 1),
                       "ms_per_frame_excluding_segmentation": round(excl, 2),
                       "fps_excluding_segmentation": round(1000 / excl, 1),
                       "stage_ms": res.stage_ms, "stage_ms_without_prefetch": serial.stage_ms,
                       "peak_rss_mb": round(peak_rss_mb(), 1), "load_average_1min": round(os.getloadavg()[0], 2)}
                rows.append(row)
                stages = " ".join(f"{k}={serial.stage_ms.get(k, 0.0):.2f}" for k in CPU_STAGES)
                print(f"{method:6s} {settings:9s} stride {stride}: {total:7.2f} ms/frame ({row['fps']:6.1f} fps) "
                      f"with prefetch; without segmentation {excl:6.2f} ms ({row['fps_excluding_segmentation']:6.1f}"
                      f" fps: {stages}); peak RSS {row['peak_rss_mb']} MB; load {row['load_average_1min']}")
    print(f"recorded in {record('map', {'benchmark': 'map', 'runs': rows})}")


if __name__ == "__main__":
    main()
