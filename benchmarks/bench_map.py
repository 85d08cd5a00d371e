"""Per-stage milliseconds, frames/s and peak memory of ``fruittrack map`` on a simulated 640x480 session.

    .venv/bin/python benchmarks/bench_map.py [--frames 300] [--stride 8 4 2] [--onnx MODEL.onnx]

Wall-clock ms/frame and frames/s are over the whole frame loop (reading and segmentation run in a prefetch thread,
overlapped with the rest). "Without segmentation" is the per-frame CPU time of the method itself (points, odometry,
tracking, mapping: what the reference's 17 ms/frame measure covers), without image I/O and segmentation; with
--onnx the ONNX model's stage is included in the wall-clock figure (any YOLO-seg export: its time does not depend on
what it detects).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

from common import peak_rss_mb, record, simulated_session


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--stride", type=int, nargs="+", default=[8, 4, 2])
    ap.add_argument("--onnx", type=Path, default=None)
    args = ap.parse_args()

    from fruittrack.config import load_config
    from fruittrack.pipeline import run_map

    seq = simulated_session(f"bench_map_{args.frames}", args.frames)[0]
    rows = []
    methods = ["masks"] + (["onnx"] if args.onnx else [])
    for method in methods:
        for stride in args.stride:
            sets = [f"dataset.image_stride={stride}", f"segmentation.method={method}"]
            if method == "onnx":
                sets.append(f"segmentation.onnx.model_path={args.onnx}")
            cfg = load_config(None, sets)
            out = Path(tempfile.mkdtemp()) / "map"
            res = run_map(seq, out, cfg)
            shutil.rmtree(out.parent)
            ms = res.stage_ms
            total = 1000.0 * res.seconds / max(res.frames, 1)
            excl = sum(ms.get(k, 0.0) for k in ("points", "odometry", "tracking", "mapping"))
            row = {"segmenter": method, "stride": stride, "frames": res.frames, "fruits": res.fruits,
                   "ms_per_frame": round(total, 2), "ms_per_frame_excluding_segmentation": round(excl, 2),
                   "fps": round(1000 / total, 1), "fps_excluding_segmentation": round(1000 / excl, 1),
                   "stage_ms": ms, "peak_rss_mb": round(peak_rss_mb(), 1)}
            rows.append(row)
            stages = " ".join(f"{k}={v:.2f}" for k, v in ms.items())
            print(f"{method:6s} stride {stride}: {total:7.2f} ms/frame ({row['fps']:6.1f} fps), without "
                  f"segmentation {excl:6.2f} ms ({row['fps_excluding_segmentation']:6.1f} fps); {stages}; "
                  f"peak RSS {row['peak_rss_mb']} MB")
    print(f"recorded in {record('map', {'benchmark': 'map', 'runs': rows})}")


if __name__ == "__main__":
    main()
