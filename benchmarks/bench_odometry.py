"""Milliseconds per frame of the ICP odometry on a simulated glasshouse session (640x480, fruittrack defaults).

    .venv/bin/python benchmarks/bench_odometry.py [--frames 150] [--stride 8 4 2] [--repeat 3] [--workers 1]

Per stride: points per frame before and after downsampling, ``register_frame`` wall and CPU milliseconds per frame
(best of --repeat runs over the same frames), its stages (downsampling, trees, ICP with the tree queries,
integration with the normals), ICP iterations, the trajectory's drift against the simulator's ground truth, and
``depth_to_points`` for reference. Also the paper's point-to-point residual at stride 8. The load average is
recorded because the machine may be shared: CPU time is the steadier figure then.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from common import peak_rss_mb, record, simulated_session


def _drift(gt: np.ndarray, est: np.ndarray) -> tuple[float, float]:
    from fruittrack.geometry import invert

    G = np.array([invert(gt[0]) @ g for g in gt])
    E = np.array([invert(est[0]) @ e for e in est])
    dist = float(np.sum(np.linalg.norm(np.diff(G[:, :3, 3], axis=0), axis=1)))
    return dist, float(np.linalg.norm(G[-1, :3, 3] - E[-1, :3, 3]))


def run(frames, gt, cfg, repeat: int, workers: int, camera=None, profile: bool = False) -> dict:
    from fruittrack.odometry import Tuning, make_odometry

    best = None
    if profile:  # once more under cProfile, not timed
        import cProfile
        import pstats

        prof, odo = cProfile.Profile(), make_odometry(cfg, camera=camera, tuning=Tuning(workers=workers))
        prof.enable()
        for pts in frames:
            odo.register_frame(pts)
        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(18)
    for _ in range(repeat):
        odo = make_odometry(cfg, camera=camera, tuning=Tuning(workers=workers))
        wall, cpu, est = [], [], []
        for pts in frames:
            w0, c0 = time.perf_counter(), time.process_time()
            res = odo.register_frame(pts)
            cpu.append(time.process_time() - c0)
            wall.append(time.perf_counter() - w0)
            est.append(res.T_world_from_base)
        if best is None or sum(cpu) < sum(best[1]):
            best = (wall, cpu, est, dict(odo.stats), odo.n_failed_total)
    wall, cpu, est, st, failed = best
    n = st["frames"]
    dist, err = _drift(gt, np.array(est))
    return {
        "ms_per_frame": round(1e3 * float(np.mean(wall)), 3),
        "ms_per_frame_median": round(1e3 * float(np.median(wall)), 3),
        "cpu_ms_per_frame": round(1e3 * float(np.mean(cpu)), 3),
        "stage_ms": {k[2:]: round(1e3 * v / n, 3) for k, v in st.items() if k.startswith("t_")},
        "iterations_per_frame": round(st["iterations"] / n, 2),
        "tree_queries_per_frame": round(st["queries"] / n, 2),
        "queried_points_per_frame": round(st["queried_points"] / n, 1),
        "main_tree_rebuilds": st["main_rebuilds"], "failed_frames": failed,
        "distance_m": round(dist, 3), "end_point_error_m": round(err, 4),
        "drift_percent": round(100 * err / dist, 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--stride", type=int, nargs="+", default=[8, 4, 2])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--workers", type=int, default=1, help="cKDTree query threads")
    ap.add_argument("--set", dest="extra", nargs="*", default=[], metavar="SECTION.KEY=VALUE",
                    help="settings for every run, e.g. the authors' odometry.depth_max_m=1.0 "
                         "dataset.stride_jitter=false")
    ap.add_argument("--profile", action="store_true", help="cProfile register_frame at the first stride (printed)")
    args = ap.parse_args()

    from fruittrack.config import load_config
    from fruittrack.io import Sequence
    from fruittrack.odometry import icp_depth_range_m, icp_voxel_sizes_m, voxel_downsample_indices
    from fruittrack.session import frame_points, icp_input

    seq = Sequence(simulated_session(f"bench_odometry_{args.frames}", args.frames)[0])
    cam = seq.camera
    depths = [seq.read_depth(i) for i in range(len(seq))]
    rows = []
    variants = [(s, "point_to_plane") for s in args.stride] + [(8, "point_to_point")]
    for stride, residual in variants:
        cfg = load_config(None, list(args.extra))
        cfg.dataset.image_stride = stride
        cfg.odometry.residual = residual
        t0 = time.perf_counter()
        cfg.odometry.image_stride = stride  # this benchmark measures the ICP at each stride itself
        frames = [frame_points(dm, cam, cfg, i, icp_depth_range_m(cfg)[1], icp_input(cfg).image_stride)[0]
                  for i, dm in enumerate(depths)]
        points_ms = 1e3 * (time.perf_counter() - t0) / len(depths)
        src = [len(voxel_downsample_indices(f, icp_voxel_sizes_m(cfg)[1])) for f in frames]
        row = {"stride": stride, "residual": residual, "frames": len(frames),
               "points_per_frame": round(float(np.mean([len(f) for f in frames])), 1),
               "icp_source_points_per_frame": round(float(np.mean(src)), 1),
               "depth_to_points_ms": round(points_ms, 3), "workers": args.workers,
               "settings": args.extra,
               **run(frames, seq.gt_poses, cfg, args.repeat, args.workers, cam,
                     args.profile and (stride, residual) == variants[0])}
        rows.append(row)
        print(f"stride {stride} {residual:14s}: {row['points_per_frame']:7.0f} pts -> "
              f"{row['icp_source_points_per_frame']:5.0f}"
              f" | register_frame {row['ms_per_frame']:6.2f} ms/frame (median {row['ms_per_frame_median']:.2f}, "
              f"CPU {row['cpu_ms_per_frame']:.2f}) | {row['iterations_per_frame']:.1f} it | drift "
              f"{row['drift_percent']:.2f} % of {row['distance_m']:.2f} m | stages "
              + " ".join(f"{k}={v:.2f}" for k, v in row["stage_ms"].items())
              + f" | depth_to_points {points_ms:.2f} ms")
    load = os.getloadavg()
    print(f"peak RSS {peak_rss_mb():.0f} MB; load average {load[0]:.2f} on {os.cpu_count()} cores")
    path = record("odometry", {"benchmark": "odometry", "runs": rows, "peak_rss_mb": round(peak_rss_mb(), 1),
                               "load_average_1min": round(load[0], 2), "repeat": args.repeat})
    print(f"recorded in {path}")


if __name__ == "__main__":
    main()
