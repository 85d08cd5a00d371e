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

The decode floor, in the same run: the time to only read every frame's colour, depth and mask PNGs on a pool of
one thread per core, measured before and after each ``map`` run (the best of the two); the wall clock of ``map``
(the whole ``run_map`` call, outputs included, and its frame loop alone) is reported as a ratio to it.
``--profile``: cProfile of the one-thread run, the calls that take the most time (own time and cumulated).

With --onnx the ONNX model's stage is included (any YOLO-seg export: its time does not depend on what it detects).
The load average is recorded beside the figures: on a shared machine they are upper bounds.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import shutil
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from common import peak_rss_mb, record, simulated_session

SETTINGS = {
    "default": [],
    "reference": ["odometry.depth_max_m=1.0", "dataset.stride_jitter=false"],
}
CPU_STAGES = ("points", "odometry", "tracking", "mapping")


def _run(seq, sets: list[str], profile: cProfile.Profile | None = None):
    """``run_map`` with ``sets``; returns its result and the wall seconds of the whole call."""
    from fruittrack.config import load_config
    from fruittrack.pipeline import run_map

    out = Path(tempfile.mkdtemp()) / "map"
    try:
        t0 = time.perf_counter()
        if profile is not None:
            profile.enable()
        res = run_map(seq, out, load_config(None, sets))
        if profile is not None:
            profile.disable()
        return res, time.perf_counter() - t0
    finally:
        shutil.rmtree(out.parent)


def decode_floor_s(seq_dir: Path) -> tuple[float, float]:
    """Wall and CPU seconds to read every frame's colour, depth and mask PNGs, one reader thread per core."""
    from fruittrack.io import Sequence
    from fruittrack.session import read_workers

    seq = Sequence(seq_dir)
    jobs = [(f, i) for i in range(len(seq)) for f in (seq.read_rgb, seq.read_depth, seq.read_mask)]
    t0, c0 = time.perf_counter(), time.process_time()
    with ThreadPoolExecutor(read_workers(0)) as pool:
        for _ in pool.map(lambda job: job[0](job[1]), jobs):
            pass
    return time.perf_counter() - t0, time.process_time() - c0


def profile_text(prof: cProfile.Profile, top: int = 25) -> str:
    buf = io.StringIO()
    st = pstats.Stats(prof, stream=buf)
    st.sort_stats("tottime").print_stats(top)
    st.sort_stats("cumulative").print_stats(top)
    return buf.getvalue()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--stride", type=int, nargs="+", default=[8, 4, 2])
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--onnx", type=Path, nargs="*", default=[], help="ONNX model(s) for --segmenter onnx runs")
    ap.add_argument("--skip-masks", action="store_true", help="only the --onnx runs")
    ap.add_argument("--profile", action="store_true", help="cProfile the one-thread run (printed)")
    ap.add_argument("--set", dest="extra", nargs="*", default=[], metavar="SECTION.KEY=VALUE",
                    help="more settings for every run (e.g. dataset.read_workers=1 for an A/B comparison)")
    args = ap.parse_args()

    from fruittrack.session import usable_cpus

    seq = simulated_session(f"bench_map_{args.frames}", args.frames)[0]
    rows = []
    methods = ([] if args.skip_masks else [("masks", None)]) + [("onnx", m) for m in args.onnx]
    for method, model in methods:
        for settings in args.settings:
            for stride in args.stride:
                sets = [f"dataset.image_stride={stride}", f"segmentation.method={method}", *SETTINGS[settings],
                        *args.extra]
                if method == "onnx":
                    sets.append(f"segmentation.onnx.model_path={model}")
                floor0, floor_cpu0 = decode_floor_s(seq)
                c0 = time.process_time()
                res, wall = _run(seq, sets)
                run_cpu = time.process_time() - c0
                floor1, floor_cpu1 = decode_floor_s(seq)
                floor, floor_cpu = min(floor0, floor1), min(floor_cpu0, floor_cpu1)
                prof = cProfile.Profile() if args.profile else None
                c0 = time.process_time()
                serial, serial_wall = _run(seq, sets + ["dataset.prefetch_frames=0"], prof)
                serial_cpu = time.process_time() - c0
                total = 1000.0 * res.seconds / max(res.frames, 1)
                # No schedule beats the run's CPU work spread over every core; on a loaded machine the ratio of
                # the CPU times is the steadier figure: the least wall / floor ratio an idle machine could give.
                cpu_bound = run_cpu / usable_cpus()
                excl = sum(serial.stage_ms.get(k, 0.0) for k in CPU_STAGES)
                # One thread: its CPU time is steadier than wall time on a loaded machine. The core's share of it
                # is taken as its share of the wall time.
                excl_cpu = excl * serial_cpu / serial_wall
                row = {"segmenter": method, "model": model and Path(model).name, "settings": settings, "extra_settings": args.extra, "stride": stride,
                       "frames": res.frames,
                       "fruits": res.fruits, "ms_per_frame": round(total, 2), "fps": round(1000 / total, 1),
                       "ms_per_frame_excluding_segmentation": round(excl, 2),
                       "fps_excluding_segmentation": round(1000 / excl, 1),
                       "cpu_ms_per_frame_excluding_segmentation_estimate": round(excl_cpu, 2),
                       "serial_cpu_over_wall": round(serial_cpu / serial_wall, 3),
                       "wall_s": round(wall, 3), "loop_s": round(res.seconds, 3), "decode_floor_s": round(floor, 3),
                       "wall_over_floor": round(wall / floor, 3), "loop_over_floor": round(res.seconds / floor, 3),
                       "run_cpu_s": round(run_cpu, 3), "decode_floor_cpu_s": round(floor_cpu, 3),
                       "cpu_over_floor_cpu": round(run_cpu / floor_cpu, 3),
                       "stage_ms": res.stage_ms, "stage_ms_without_prefetch": serial.stage_ms,
                       "peak_rss_mb": round(peak_rss_mb(), 1), "load_average_1min": round(os.getloadavg()[0], 2)}
                rows.append(row)
                stages = " ".join(f"{k}={serial.stage_ms.get(k, 0.0):.2f}" for k in CPU_STAGES)
                print(f"{method:6s} {Path(model).name + ' ' if model else ''}{settings:9s} stride {stride}: {total:7.2f} ms/frame ({row['fps']:6.1f} fps) "
                      f"with prefetch; without segmentation {excl:6.2f} ms (CPU ~{excl_cpu:.2f} ms; one thread got "
                      f"{100 * serial_cpu / serial_wall:.0f} % of a core) ({row['fps_excluding_segmentation']:6.1f} "
                      f"fps: {stages}); wall {wall:.2f} s = {row['wall_over_floor']:.2f}x the decode floor "
                      f"{floor:.2f} s (loop {row['loop_over_floor']:.2f}x); CPU {run_cpu:.2f} s = "
                      f"{row['cpu_over_floor_cpu']:.2f}x the floor's {floor_cpu:.2f} s CPU (over "
                      f"{usable_cpus()} cores at best {cpu_bound:.2f} s); peak RSS {row['peak_rss_mb']} MB; "
                      f"load {row['load_average_1min']}", flush=True)
                if prof is not None:
                    print(profile_text(prof))
    print(f"recorded in {record('map', {'benchmark': 'map', 'runs': rows})}")


if __name__ == "__main__":
    main()
