"""Rendering speed of the simulator: N frames at 640x480 of the default row.

    .venv/bin/python benchmarks/bench_render.py [--frames 60] [--no-noise] [--full]

Prints ms/frame and frames/s of the renderer (one cast_rays call per frame + shading), of the sensor noise model and,
with --full, of a whole ``simulate`` run (render + noise + PNG writing + ground truth), the peak RSS, and appends a
record with machine info to benchmarks/results/render.json. The load average is recorded too: other processes on a
shared machine slow the numbers down.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "render.json"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--no-noise", action="store_true")
    ap.add_argument("--full", action="store_true", help="also time a whole simulate() run of --frames frames")
    ap.add_argument("--no-record", action="store_true", help="do not append to benchmarks/results/render.json")
    args = ap.parse_args(argv)

    from fruittrack.config import Config
    from fruittrack.simulation import scene as sc
    from fruittrack.simulation import session_states
    from fruittrack.simulation.render import NoiseModel, Renderer

    cfg = Config()
    sim = cfg.simulation
    sim.noise = not args.no_noise
    t0 = time.perf_counter()
    row, states = session_states(sim, 0, 1)
    w, h, K = sc.intrinsics(sim)
    renderer = Renderer(sc.static_parts(row) + sc.dynamic_parts(states[0][0]), w, h, K)
    poses = sc.trajectory(sim, args.frames, np.random.default_rng(0), np.eye(4))
    T_bc = sc.base_from_camera(sim)
    renderer.render(poses[0] @ T_bc)  # the first query builds the BVH
    build_s = time.perf_counter() - t0
    noise = NoiseModel.from_config(sim)

    c0, t0 = time.process_time(), time.perf_counter()
    outs = []
    for i in range(args.frames):
        outs.append(renderer.render(poses[i] @ T_bc))
        if len(outs) > 4:
            outs.pop(0)
    render_s, render_cpu = time.perf_counter() - t0, time.process_time() - c0
    c0, t0 = time.process_time(), time.perf_counter()
    for i in range(args.frames):
        noise.apply(outs[i % len(outs)], np.random.default_rng(i))
    noise_s, noise_cpu = time.perf_counter() - t0, time.process_time() - c0

    record = {
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "frames": args.frames,
        "width": w,
        "height": h,
        "triangles": renderer.n_triangles,
        "noise": sim.noise,
        "scene_build_s": round(build_s, 3),
        "render_ms_per_frame": round(1000 * render_s / args.frames, 2),
        "render_fps": round(args.frames / render_s, 2),
        "render_cpu_ms_per_frame": round(1000 * render_cpu / args.frames, 2),
        "noise_ms_per_frame": round(1000 * noise_s / args.frames, 2),
        "noise_cpu_ms_per_frame": round(1000 * noise_cpu / args.frames, 2),
    }
    if args.full:
        from fruittrack.simulation import simulate

        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            c0 = time.process_time()
            simulate(Path(tmp) / "out", cfg, sessions=1, seed=0, frames=args.frames, contact_sheet=False)
            full_s, full_cpu = time.perf_counter() - t0, time.process_time() - c0
        record["simulate_ms_per_frame"] = round(1000 * full_s / args.frames, 2)
        record["simulate_fps"] = round(args.frames / full_s, 2)
        record["simulate_cpu_ms_per_frame"] = round(1000 * full_cpu / args.frames, 2)
    record["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    record["machine"] = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_average_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None,
    }
    try:
        import open3d

        record["open3d"] = open3d.__version__
    except Exception:  # noqa: BLE001 - informational only
        pass

    print(f"scene: {record['triangles']} triangles, {w}x{h}, build + first query {build_s:.2f} s")
    print(f"render: {record['render_ms_per_frame']:.1f} ms/frame, {record['render_fps']:.1f} frames/s "
          f"(cpu {record['render_cpu_ms_per_frame']:.1f} ms/frame)")
    print(f"noise:  {record['noise_ms_per_frame']:.1f} ms/frame")
    if args.full:
        print(f"simulate (render + noise + PNGs + ground truth): {record['simulate_ms_per_frame']:.1f} ms/frame, "
              f"{record['simulate_fps']:.1f} frames/s")
    print(f"peak RSS: {record['peak_rss_mb']:.0f} MB; {record['machine']['cpu_count']} CPUs, "
          f"load average {record['machine']['load_average_1min']}")
    if not args.no_record:
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        try:
            data = json.loads(RESULTS.read_text()) if RESULTS.exists() else []
        except json.JSONDecodeError:
            data = []
        if not isinstance(data, list):
            data = [data]
        data.append(record)
        RESULTS.write_text(json.dumps(data, indent=2) + "\n")
        print(f"appended to {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
